"""tables.md of this folder from runs.csv: per setting and deployment the mean return over seeds
± its standard error per parameter, and the paired difference that redm.mirror_states makes
(same seeds, same deployment, same episodes).

    python3 summary.py runs.csv > tables.md
"""
import csv
import math
import sys
from collections import defaultdict

rows = list(csv.DictReader(open(sys.argv[1])))
ret = defaultdict(dict)  # (setting, variant, param) -> seed -> return
machines = defaultdict(set)  # setting -> machines of its trained policies (random rows aside)
for r in rows:
    ret[(r["setting"], r["variant"], float(r["param"]))][int(r["seed"])] = float(r["return"])
    if r["variant"] != "random":
        machines[r["setting"]].add(r["machine"])


def mse(xs):
    m = sum(xs) / len(xs)
    se = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1) / len(xs)) if len(xs) > 1 else float("nan")
    return m, se


PAIRS = [("IP configs/inverted_pendulum_symmetric.toml", "IP configs/inverted_pendulum_symmetric.toml + redm.mirror_states"),
         ("Acrobot configs/acrobot_field.toml", "Acrobot configs/acrobot_field.toml + redm.mirror_states")]
# runs of the file without the key on the machine of the runs with it, where that is another one
RERUN = {"Acrobot configs/acrobot_field.toml": "Acrobot configs/acrobot_field.toml (rerun on the Acrobot machine)"}
LABEL = {0: "without", 1: "+ mirror_states", 2: "without, rerun on the new runs' machine"}
# Acrobot's random policy scores −500 on every seed and dt, the expert (PPO) −73.5
# (../acrobot_gain_and_schedule/tabulate.py); InvertedPendulum's random rows are in runs.csv.
ACRO_RANDOM, ACRO_EXPERT = -500.0, -73.5
for base, new in PAIRS:
    params = sorted({p for (s, v, p) in ret if s == new})
    if not params:
        continue
    print(f"## {new}\n")
    print("| deployment | setting | seeds | " + " | ".join(f"{p:g}" for p in params) + " |")
    print("|---|---|---|" + "---|" * len(params))
    for variant in ["mirror_policy", "plain", "random"]:
        for i, setting in enumerate([base, new, RERUN.get(base)]):
            cells, seeds = [], set()
            for p in params:
                d = ret.get((setting, variant, p), {})
                if d:
                    seeds |= set(d)
                    m, se = mse(list(d.values()))
                    cells.append(f"{m:.1f} ± {se:.1f}")
                else:
                    cells.append("")
            if seeds:
                print(f"| {variant} | {LABEL[i]} | {min(seeds)}–{max(seeds)} | " + " | ".join(cells) + " |")
    for i, setting in enumerate([base, new, RERUN.get(base)]):
        if machines.get(setting):
            print(f"\n{LABEL[i]}: {', '.join(sorted(machines[setting]))}", end="")
    print()
    cross = machines[base] != machines[new]
    if base.startswith("Acrobot"):
        print(f"\nRelative (m − random) / (expert − random), random {ACRO_RANDOM:g}, expert {ACRO_EXPERT:g}; yes: above random + 2 SE.\n")
        print("| deployment | setting | " + " | ".join(f"{p:g}" for p in params) + " |")
        print("|---|---|" + "---|" * len(params))
        for variant in ["mirror_policy", "plain"]:
            for i, setting in enumerate([base, new, RERUN.get(base)]):
                cells = []
                for p in params:
                    d = ret.get((setting, variant, p), {})
                    if len(d) < 2:
                        break
                    m, se = mse(list(d.values()))
                    cells.append(f"{(m - ACRO_RANDOM) / (ACRO_EXPERT - ACRO_RANDOM):.2f} ({'yes' if m - 2 * se > ACRO_RANDOM else 'no'})")
                if len(cells) == len(params):
                    print(f"| {variant} | {LABEL[i]} | " + " | ".join(cells) + " |")
    print("\nPaired, + mirror_states − without (same seeds and episodes" + (", different machines, so the runs"
          " differ from the first iteration on and the pairing shares only the seeds" if cross else "")
          + "): mean ± SE, seeds higher / seeds.\n")
    print("| deployment | " + " | ".join(f"{p:g}" for p in params) + " |")
    print("|---|" + "---|" * len(params))
    for variant in ["mirror_policy", "plain"]:
        cells = []
        for p in params:
            a, b = ret.get((base, variant, p), {}), ret.get((new, variant, p), {})
            common = sorted(set(a) & set(b))
            if len(common) < 2:
                cells.append("")
                continue
            m, se = mse([b[s] - a[s] for s in common])
            cells.append(f"{m:+.1f} ± {se:.1f} ({sum(b[s] > a[s] for s in common)}/{len(common)})")
        if any(cells):
            print(f"| {variant} | " + " | ".join(cells) + " |")
    print()
