"""What an exported Acrobot policy does in the real env (dt 0.2, episodes 0-2): mean |a|, mean a,
how often sign(a) = sign(θ̇2) (energy pumping: the sign(θ̇2) rule of heuristics.py solves the task),
corr(a, θ̇2) and the highest tip height reached (the goal is > 1).

`.venv/bin/python results/acrobot_kinematic_probes/behaviour.py RUN_DIR/export`"""
import os, sys, numpy as np, gymnasium as gym
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "scripts"))
import redm_envs
from redm_policy import RedmPolicy
pol = RedmPolicy(sys.argv[1])
for dt in [0.2]:
    env = gym.make("redm/AcrobotContinuous-v1", dt=dt)
    for ep in range(3):
        o,_ = env.reset(seed=ep); pol.reset(); A=[]; W=[]; H=[]
        R=0
        while True:
            a = pol.act(o); A.append(float(a[0])); W.append(o[5]); H.append(-o[0] - (o[0]*o[2]-o[1]*o[3]))
            o,r,te,tr,_ = env.step(a); R+=r
            if te or tr: break
        A=np.array(A); W=np.array(W)
        print(f"dt {dt} ep {ep}: return {R:.0f} mean|a| {np.abs(A).mean():.2f} mean a {A.mean():+.2f} agree(sign a, sign w2) {np.mean(np.sign(A)==np.sign(W)):.2f} corr(a,w2) {np.corrcoef(A,W)[0,1]:+.2f} max height {max(H):.2f} first actions {np.round(A[:8],2)}")
