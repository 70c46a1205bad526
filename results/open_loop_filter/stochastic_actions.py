"""Deterministic (tanh of the mean, as `redm eval`) against sampled actions for trained Acrobot
policies, 10 real episodes each at dt 0.2 and 0.3 (seeds 20000 + i), to see whether the policies'
constant torque is an artefact of acting deterministically. Reads each run's export/.

`python results/open_loop_filter/stochastic_actions.py RUNS_DIR ...`"""
import sys, json, glob, numpy as np, torch
import os
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "scripts"))
import redm_envs
from redm_policy import RedmPolicy
torch.set_num_threads(1)
def run(exp, dt, eps, mode, seed):
    pol = RedmPolicy(exp); bound = pol.spec["action_bound"]; rng = np.random.default_rng(seed)
    env = redm_envs.make("redm/AcrobotContinuous-v1", dt=dt); rets = []
    for e in range(eps):
        obs, _ = env.reset(seed=seed + e); pol.reset(); R = 0.0
        while True:
            o = np.asarray(obs, np.float32)
            if pol.last is not None:
                s, a = pol.last
                feat = np.concatenate([s, a, o - s]); pol.window = np.concatenate([pol.window[1:], feat[None]], 0)
                pol.valid = np.concatenate([pol.valid[1:], [1.0]]).astype(np.float32)
            with torch.no_grad():
                out = pol.module(torch.from_numpy(o[None]), torch.from_numpy(pol.window[None]), torch.from_numpy(pol.valid[None]))[0].numpy()
            ad = pol.act_dim
            if mode == "det": a = out[:ad]
            else: a = (bound * np.tanh(out[ad:2*ad] + np.exp(out[2*ad:]) * rng.standard_normal(ad))).astype(np.float32)
            pol.last = (o, a)
            obs, r, term, trunc, _ = env.step(a); R += r
            if term or trunc: break
        rets.append(R)
    return float(np.mean(rets))
runs = sys.argv[1:]
for dt in (0.2, 0.3):
    for run_dir in runs:
        exp = glob.glob(run_dir + "/acrobot/*/*/export")[0]
        print(dt, run_dir.split("/")[-1], "det %.1f" % run(exp, dt, 10, "det", 20000), "stoch %.1f" % run(exp, dt, 10, "stoch", 20000), flush=True)
