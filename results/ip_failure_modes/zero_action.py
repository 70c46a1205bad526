"""Steps the real InvertedPendulum survives under the zero action from gymnasium's resets.

Prints the min / 10th / 50th / 90th percentile / max over 50 resets (seeds 0-49) per gravity
scale: the upright state is unstable, so doing nothing never balances.

    python results/ip_failure_modes/zero_action.py
"""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "scripts"))
import redm_envs  # noqa: E402

for g in [0.5, 1.0, 1.5]:
    env = redm_envs.make("redm/InvertedPendulum-v5", gravity_scale=g)
    steps = []
    for seed in range(50):
        env.reset(seed=seed)
        for t in range(1000):
            _, _, term, trunc, _ = env.step(np.zeros(1))
            if term or trunc:
                break
        steps.append(t + 1)
    print(f"gravity {g}: steps survived, min / p10 / median / p90 / max = {np.percentile(steps, [0, 10, 50, 90, 100])}")
