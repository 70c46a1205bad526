"""Tables of runs.csv: per variant and dt, mean ± std over seeds, the 2-SE test against the random
policy (−500 on every seed and dt), the relative score against PPO's −73.5, and the paired
difference to a base variant (default `g10-100`, the shipped config) on the seeds both have.

`python3 results/acrobot_gain_and_schedule/tabulate.py results/acrobot_gain_and_schedule/runs.csv [BASE]`"""
import csv, math, sys
from collections import defaultdict

RANDOM, EXPERT = -500.0, -73.5
BASE = sys.argv[2] if len(sys.argv) > 2 else "g10-100"
rows = list(csv.DictReader(open(sys.argv[1])))
ret = defaultdict(dict)  # (variant, dt) -> seed -> return
for r in rows:
    ret[(r["variant"], r["dt"])][int(r["seed"])] = float(r["return"])
variants = list(dict.fromkeys(r["variant"] for r in rows))
dts = sorted({r["dt"] for r in rows}, key=float)


def stats(xs):
    m = sum(xs) / len(xs)
    sd = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else float("nan")
    return m, sd, sd / math.sqrt(len(xs))


print("| variant | n | " + " | ".join(f"dt {d}" for d in dts) + " | relative (mean over dt) | seeds better than −450 anywhere |")
print("|---|---|" + "---|" * len(dts) + "---|---|")
for v in variants:
    cells, rel = [], []
    for d in dts:
        xs = list(ret[(v, d)].values())
        m, sd, se = stats(xs)
        cells.append(f"{m:.1f} ± {sd:.1f}" + (" (**yes**)" if m > RANDOM + 2 * se else " (no)"))
        rel.append((m - RANDOM) / (EXPERT - RANDOM))
    seeds = sorted(ret[(v, dts[0])])
    good = sum(any(ret[(v, d)].get(s, RANDOM) > -450 for d in dts) for s in seeds)
    print(f"| {v} | {len(seeds)} | " + " | ".join(cells) + f" | {sum(rel) / len(rel):.2f} ({min(rel):.2f} … {max(rel):.2f}) | {good} |")
print("\n(yes / no: above random + 2 SE.) Paired difference to " + BASE + " (mean ± SE over the common seeds):\n")
print("| variant | common seeds | " + " | ".join(f"dt {d}" for d in dts) + " |")
print("|---|---|" + "---|" * len(dts))
for v in variants:
    if v == BASE:
        continue
    common = sorted(set(ret[(v, dts[0])]) & set(ret[(BASE, dts[0])]))
    if len(common) < 2:
        continue
    cells = []
    for d in dts:
        m, _, se = stats([ret[(v, d)][s] - ret[(BASE, d)][s] for s in common])
        cells.append(f"{m:+.1f} ± {se:.1f}")
    print(f"| {v} | {len(common)} | " + " | ".join(cells) + " |")
print("\nPer seed (dt " + " / ".join(dts) + "):\n")
for v in variants:
    for s in sorted(ret[(v, dts[0])]):
        print(f"- {v} seed {s}: " + " / ".join(f"{ret[(v, d)][s]:.1f}" for d in dts))
