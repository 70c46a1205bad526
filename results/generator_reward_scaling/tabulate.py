"""Tables of results/generator_reward_scaling/runs.csv: per variant and parameter, mean ± std over
seeds, the per-seed values, paired differences (norm - raw, or every variant - BASE when BASE is
given; a comma-separated BASE names one per setting, the first the setting has) where both
variants ran a seed, and, where the random policy was evaluated on the same
episodes (variant "random"), whether a variant's mean is above random + 2 SE and how many seeds are
above their random episodes.

    python3 tabulate.py runs.csv [BASE[,BASE...]] > tables.md
"""
import collections
import csv
import statistics as st
import sys

rows = list(csv.DictReader(open(sys.argv[1] if len(sys.argv) > 1 else "runs.csv")))
BASES = sys.argv[2].split(",") if len(sys.argv) > 2 else []
by = collections.defaultdict(dict)  # (setting, variant) -> param -> seed -> return
for r in rows:
    by[(r["setting"], r["variant"])].setdefault(float(r["param"]), {})[int(r["seed"])] = float(r["return"])


def ms(xs):
    return f"{st.mean(xs):.1f} ± {st.stdev(xs):.1f}" if len(xs) > 1 else f"{xs[0]:.1f}"


def vs_random(setting, variants, params):
    rnd = by.get((setting, "random"))
    if not rnd:
        return
    print("| parameter | random | " + " | ".join(f"{v} > random + 2 SE | {v}: seeds above random" for v in variants) + " |")
    print("|---" * (2 + 2 * len(variants)) + "|")
    for p in params:
        q = rnd.get(p, {})
        line = f"| {p:g} | {ms(list(q.values()))} |"
        for v in variants:
            d = by[(setting, v)].get(p, {})
            common = sorted(set(d) & set(q))
            if len(common) < 2:
                line += " — | — |"
                continue
            a, b = [d[s] for s in common], [q[s] for s in common]
            se = ((st.stdev(a) ** 2 + st.stdev(b) ** 2) / len(common)) ** 0.5
            beats = st.mean(a) - st.mean(b) > 2 * se
            line += f" {'yes' if beats else 'no'} | {sum(x > y for x, y in zip(a, b))}/{len(common)} |"
        print(line)
    print()


for setting in sorted({s for s, _ in by}):
    variants = sorted(v for s, v in by if s == setting and v != "random")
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
    vs_random(setting, variants, params)
    base = next((b for b in BASES if b in variants), None)
    if base:
        others = [v for v in variants if v != base]
        print(f"Paired difference to {base} (mean ± SE over the common seeds):\n")
        print("| parameter | " + " | ".join(f"{v} − {base} (n)" for v in others) + " |")
        print("|---" * (len(others) + 1) + "|")
        for p in params:
            cells = []
            for v in others:
                a, b = by[(setting, v)].get(p, {}), by[(setting, base)].get(p, {})
                diff = [a[s] - b[s] for s in sorted(set(a) & set(b))]
                cells.append(f"{st.mean(diff):+.1f} ± {st.stdev(diff) / len(diff) ** 0.5:.1f} ({len(diff)})" if len(diff) > 1 else "—")
            print(f"| {p:g} | " + " | ".join(cells) + " |")
        print()
