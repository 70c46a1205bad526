"""What trained Acrobot policies do in the real Acrobot (dt 0.2, one episode from the reset of
seed 20000): mean action, mean |action|, fraction saturated (|a| > 0.95), the correlation of the
action with sign θ̇2 and sign θ̇1 (a pump has |corr| near 1), the episode's length and the
highest tip height reached (the goal is > 1). A policy whose mean action is about its mean |action|
holds a near-constant torque.

`python results/open_loop_filter/policy_actions.py RUNS_DIR ...` (each a `run.runs_dir` of one
`redm train`, holding acrobot/<algo>/<time>/export)"""
import glob, os, sys
import numpy as np, torch
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "scripts"))
import redm_envs
from redm_policy import RedmPolicy

torch.set_num_threads(1)
for runs_dir in sys.argv[1:]:
    policy = RedmPolicy(glob.glob(os.path.join(runs_dir, "acrobot", "*", "*", "export"))[0])
    env = redm_envs.make("redm/AcrobotContinuous-v1", dt=0.2)
    obs, _ = env.reset(seed=20000)
    acts, observations = [], []
    for _ in range(500):
        a = policy.act(obs)
        acts.append(a[0])
        observations.append(obs)
        obs, _, terminated, _, _ = env.step(a)
        if terminated:
            break
    a, o = np.array(acts), np.array(observations)
    corr = lambda x: np.corrcoef(a, np.sign(x))[0, 1] if a.std() > 0 else 0.0
    tip = -o[:, 0] - (o[:, 0] * o[:, 2] - o[:, 1] * o[:, 3])
    print(f"{os.path.basename(runs_dir.rstrip('/')):<14} steps {len(a):3d}  mean a {a.mean():+.2f}  |a| {np.abs(a).mean():.2f}  saturated {(np.abs(a) > 0.95).mean():.2f}"
          f"  corr(a, sign θ̇2) {corr(o[:, 5]):+.2f}  corr(a, sign θ̇1) {corr(o[:, 4]):+.2f}  highest tip {tip.max():+.2f}", flush=True)
