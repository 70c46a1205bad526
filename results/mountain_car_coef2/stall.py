"""Why MountainCar's coef 2.0 fails (session 32). Two measurements in the real env
(`redm/MountainCarContinuous-v0`, gymnasium, 999 steps, starts x ~ U[-0.6, -0.4], v = 0):

1. Energy pumping a = m·sign(v) (a = m at v = 0) for magnitudes m: the smallest m that reaches the
   goal per coef. Policies that save energy with m ≈ 0.5-0.7 solve coefs 2.5-4.0 but not 2.0.
2. Exported redm policies (`redm export` folders given on the command line): per coef the return,
   episode length, mean |a| and the x range visited. A stall shows as a narrow x range at 999 steps.

    python results/mountain_car_coef2/stall.py EXPORT_DIR... > results/mountain_car_coef2/stall.md
"""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "scripts"))
import redm_envs  # noqa: E402
from redm_policy import RedmPolicy  # noqa: E402

COEFS = [2.0, 2.5, 3.0, 3.5, 4.0]


def episode(coef, act, seed):
    env = redm_envs.make("redm/MountainCarContinuous-v0", coef=coef)
    obs, _ = env.reset(seed=seed)
    ret, xs, mags = 0.0, [], []
    for t in range(999):
        a = float(np.clip(act(obs), -1.0, 1.0))
        obs, r, term, trunc, _ = env.step(np.array([a], dtype=np.float32))
        ret += r
        xs.append(float(obs[0]))
        mags.append(abs(a))
        if term or trunc:
            break
    return ret, t + 1, float(np.mean(mags)), min(xs), max(xs)


def main():
    seeds = range(10)
    print("## Energy pumping a = m·sign(v): mean return over 10 episodes (solved episodes)\n")
    mags = [0.5, 0.6, 0.7, 0.75, 0.8, 0.9, 1.0]
    print("| coef | " + " | ".join(f"m = {m}" for m in mags) + " |")
    print("|---" * (len(mags) + 1) + "|")
    for c in COEFS:
        cells = []
        for m in mags:
            res = [episode(c, lambda o, m=m: m if o[1] >= 0 else -m, s) for s in seeds]
            cells.append(f"{np.mean([r[0] for r in res]):.1f} ({sum(r[0] > 0 for r in res)})")
        print(f"| {c} | " + " | ".join(cells) + " |")
    for d in sys.argv[1:]:
        print(f"\n## Policy `{d}`: return, length, mean |a|, x range (episode seed 0, 3 episodes' mean)\n")
        print("| coef | return | length | mean abs(a) | min x | max x |")
        print("|---|---|---|---|---|---|")
        pol = RedmPolicy(d)
        for c in COEFS:
            res = []
            for s in range(3):
                pol.reset()
                res.append(episode(c, lambda o: pol.act(o)[0], s))
            r = np.mean(res, axis=0)
            print(f"| {c} | {r[0]:.1f} | {r[1]:.0f} | {r[2]:.2f} | {r[3]:.2f} | {r[4]:.2f} |")


if __name__ == "__main__":
    main()
