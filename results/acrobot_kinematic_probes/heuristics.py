"""Real returns of hand-written torque rules on the continuous Acrobot (5 episodes, seeds 0-4).

Run from anywhere with the redm venv: `.venv/bin/python results/acrobot_kinematic_probes/heuristics.py`."""
import os, sys, numpy as np, gymnasium as gym
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "scripts"))
import redm_envs
pols = {
 "sign(w1)": lambda o: np.sign(o[4]),
 "sign(w2)": lambda o: np.sign(o[5]),
 "-sign(w2)": lambda o: -np.sign(o[5]),
 "sign(w1+w2)": lambda o: np.sign(o[4]+o[5]),
 "clip(w1)": lambda o: np.clip(o[4],-1,1),
 "random": lambda o: np.random.uniform(-1,1),
}
for dt in [0.15,0.2,0.25,0.3,0.4]:
    env = gym.make("redm/AcrobotContinuous-v1", dt=dt)
    row=[]
    for name,p in pols.items():
        rs=[]
        for ep in range(5):
            o,_=env.reset(seed=ep); R=0
            while True:
                o,r,te,tr,_=env.step(np.array([p(o)],dtype=np.float32)); R+=r
                if te or tr: break
            rs.append(R)
        row.append(f"{name}={np.mean(rs):.0f}")
    print(dt, " ".join(row))
