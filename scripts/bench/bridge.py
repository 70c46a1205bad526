"""Reference for `redm bench bridge`: a plain Python loop stepping the same gymnasium env.

Actions are drawn up front (as redm does), so both loops time env stepping, not action sampling.
Prints one JSON line: {"steps_per_s": [...one per repeat...]}.
"""

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import redm_envs  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--env-id", required=True)
    ap.add_argument("--param-name", required=True)
    ap.add_argument("--param", type=float, required=True)
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    env = redm_envs.make(args.env_id, **{args.param_name: args.param})
    low, high = env.action_space.low, env.action_space.high
    actions = np.random.default_rng(args.seed).uniform(low, high, size=(args.steps,) + low.shape).astype(np.float32)
    rates = []
    for r in range(args.repeats):
        env.reset(seed=args.seed + r)
        t0 = time.perf_counter()
        for a in actions:
            obs, reward, terminated, truncated, info = env.step(a)
            if terminated or truncated:
                env.reset()
        rates.append(args.steps / (time.perf_counter() - t0))
    print(json.dumps({"steps_per_s": rates}))


if __name__ == "__main__":
    main()
