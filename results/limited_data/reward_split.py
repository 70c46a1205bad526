"""Split a HalfCheetah policy's return into its forward and control terms (session 13).

HalfCheetah's reward is forward velocity - 0.1 |a|^2 per step; a return below the random policy's
can come from running backwards or from large actions. For each exported run directory this plays
one 1000-step episode at gravity 1.0 (reset seed 20000, the exported policy as `redm_policy.RedmPolicy`
acts) and prints both sums, the mean |a| and the fraction of saturated action entries.

Usage (the venv of scripts/setup.sh):  python reward_split.py RUN_DIR [RUN_DIR ...]
"""
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "scripts"))
import gymnasium as gym  # noqa: E402
import redm_envs  # noqa: E402,F401  (registers the redm/ ids)
from redm_policy import RedmPolicy  # noqa: E402

torch.set_num_threads(1)
print("| run | return | forward | control | mean abs(a) | share abs(a) > 0.95 |")
print("|---|---|---|---|---|---|")
for run in sys.argv[1:]:
    policy, env = RedmPolicy(os.path.join(run, "export")), gym.make("redm/HalfCheetah-v5")
    obs, _ = env.reset(seed=20000)
    policy.reset()
    forward = control = 0.0
    actions = []
    for _ in range(1000):
        a = policy.act(obs)
        actions.append(a)
        obs, _, terminated, truncated, info = env.step(a)
        forward += info["reward_forward"]
        control += info["reward_ctrl"]
        if terminated or truncated:
            break
    a = np.abs(np.array(actions))
    print(f"| {run} | {forward + control:.1f} | {forward:.1f} | {control:.1f} | {a.mean():.2f} | {(a > 0.95).mean():.2f} |")
