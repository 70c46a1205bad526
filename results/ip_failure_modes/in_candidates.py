"""How long a run's final policy survives in its own final candidates from the real start.

For every candidate of RUNS/runs_s{S}'s export (export/models/model_*.pt) and its action-mirrored
twin T(s, -a) (the set the policy rehearsed in with `redm.mirror_actions`), plays the exported
policy from 3 real start states (gymnasium's reset: qpos, qvel ~ U(+-0.01)) for at most 300 steps
with the candidate's noise drawn, and prints the step it ends at and x after 20 steps; the
summary line counts the worlds it survives 300 steps in at least once. Seeded (numpy 0, torch 0).

    python results/ip_failure_modes/in_candidates.py RUNS 0,1,2
"""
import glob
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "scripts"))
from analysis import load_models  # noqa: E402
from redm_policy import RedmPolicy  # noqa: E402

root, seeds = sys.argv[1], [int(s) for s in sys.argv[2].split(",")]
torch.manual_seed(0)
rng = np.random.default_rng(0)
for s in seeds:
    export = glob.glob(f"{root}/runs_s{s}/inverted-pendulum/*/*/export")[0]
    policy = RedmPolicy(export)
    survived, worlds, lines = 0, 0, []
    for k, model in enumerate(load_models(f"{export}/models")):
        for sign in (1.0, -1.0):
            ends = []
            for _ in range(3):
                obs = rng.uniform(-0.01, 0.01, 4).astype(np.float32)
                policy.reset()
                x20 = None
                for t in range(300):
                    a = np.clip(policy.act(obs), -3, 3).astype(np.float32)
                    with torch.no_grad():
                        out = model(torch.from_numpy(obs[None]), torch.from_numpy(sign * a[None]), torch.randn(1, 4))[0].numpy()
                    obs = out[:4]
                    x20 = obs[0] if t == 19 else x20
                    if out[5] > 0.5:
                        break
                ends.append(f"T {t + 1:3d} x20 {'  -  ' if x20 is None else f'{x20:+.2f}'}")
            worlds += 1
            survived += any(e.startswith("T 300") for e in ends)
            lines.append(f"  model_{k:03d}{'+' if sign > 0 else '-'}: " + " | ".join(ends))
    print(f"seed {s}: survives 300 steps in {survived} of {worlds} worlds")
    print("\n".join(lines))
