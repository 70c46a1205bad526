"""What an exported MountainCar policy does in the real env (coef 3.0, episodes 0-1): return,
how often sign(a) = sign(v) (pumping: pushing the way the car already moves), mean a, the range of
x reached, and steps spent at the left wall (x = -1.2).

`python results/zero_data_probes_s9/behaviour_mc.py RUN_DIR/export`"""
import os, sys, numpy as np, gymnasium as gym
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "scripts"))
import redm_envs
from redm_policy import RedmPolicy
pol = RedmPolicy(sys.argv[1])
env = redm_envs.make("redm/MountainCarContinuous-v0", coef=3.0)
for ep in range(2):
    o, _ = env.reset(seed=ep); pol.reset(); A = []; X = []; V = []; R = 0.0
    while True:
        a = pol.act(o); A.append(float(a[0])); X.append(o[0]); V.append(o[1])
        o, r, te, tr, _ = env.step(a); R += r
        if te or tr: break
    A, X, V = map(np.array, (A, X, V))
    moving = np.abs(V) > 1e-4
    print(f"ep {ep}: return {R:.1f} steps {len(A)} agree(sign a, sign v) {np.mean(np.sign(A[moving]) == np.sign(V[moving])):.2f} "
          f"mean a {A.mean():+.2f} x in [{X.min():.2f}, {X.max():.2f}] steps at left wall {int(np.sum(X <= -1.199))} "
          f"first actions {np.round(A[:6], 2)}")
