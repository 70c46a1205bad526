"""Tables of results/generator_reward_scaling/runs.csv: per variant and parameter, mean ± std over
seeds, the per-seed values, and paired differences (norm - raw) where both variants ran a seed.

    python3 tabulate.py runs.csv > tables.md
"""
import collections
import csv
import statistics as st
import sys

rows = list(csv.DictReader(open(sys.argv[1] if len(sys.argv) > 1 else "runs.csv")))
by = collections.defaultdict(dict)  # (setting, variant) -> param -> seed -> return
for r in rows:
    by[(r["setting"], r["variant"])].setdefault(float(r["param"]), {})[int(r["seed"])] = float(r["return"])


def ms(xs):
    return f"{st.mean(xs):.1f} ± {st.stdev(xs):.1f}" if len(xs) > 1 else f"{xs[0]:.1f}"


for setting in sorted({s for s, _ in by}):
    variants = sorted(v for s, v in by if s == setting)
    params = sorted({p for v in variants for p in by[(setting, v)]})
    print(f"### {setting}\n")
    print("| parameter | " + " | ".join(f"{v}: mean ± std (n)" for v in variants) + (" | norm − raw, paired (n) |" if {"norm", "raw"} <= set(variants) else " |"))
    print("|---" * (len(variants) + 1 + ({"norm", "raw"} <= set(variants))) + "|")
    for p in params:
        cells = []
        for v in variants:
            d = by[(setting, v)].get(p, {})
            cells.append(f"{ms(list(d.values()))} ({len(d)})" if d else "—")
        line = f"| {p:g} | " + " | ".join(cells)
        if {"norm", "raw"} <= set(variants):
            a, b = by[(setting, "norm")].get(p, {}), by[(setting, "raw")].get(p, {})
            common = sorted(set(a) & set(b))
            diff = [a[s] - b[s] for s in common]
            line += f" | {ms(diff)} ({len(diff)})" if diff else " | —"
        print(line + " |")
    print()
    for v in variants:
        seeds = sorted({s for d in by[(setting, v)].values() for s in d})
        print(f"- {v}, per seed (parameters {', '.join(f'{p:g}' for p in params)}): " + "; ".join(f"seed {s}: " + " / ".join(f"{by[(setting, v)][p][s]:.1f}" if s in by[(setting, v)].get(p, {}) else "—" for p in params) for s in seeds))
    print()
