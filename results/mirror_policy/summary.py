"""One line per setting and deployment of runs.csv: means over seeds per parameter, z of the mean
above the random policy's (InvertedPendulum; SE over seeds), median seed, and the paired
difference mirror_policy − plain (mean ± SE, seeds higher).

    python3 summary.py runs.csv > summary.md
"""
import collections
import csv
import math
import statistics as st
import sys

by = collections.defaultdict(lambda: collections.defaultdict(dict))
for r in csv.DictReader(open(sys.argv[1])):
    by[(r["setting"], r["variant"])][float(r["param"])][int(r["seed"])] = float(r["return"])
se = lambda v: st.stdev(v) / math.sqrt(len(v))
print("| setting | deployed | " + " | ".join(f"p{i + 1}" for i in range(5)) + " | median seed | z above random | paired mirror − plain (SE), seeds higher |")
print("|---" * 10 + "|")
for setting in sorted({s for s, _ in by}):
    params = sorted(by[(setting, "plain")])
    rnd = by.get((setting, "random"))
    for v in ["plain", "mirror_policy"]:
        d = by[(setting, v)]
        seeds = sorted(d[params[0]])
        means = [st.mean(d[p][s] for s in seeds) for p in params]
        med = [st.median(d[p][s] for s in seeds) for p in params]
        z = [(st.mean(d[p][s] for s in seeds) - st.mean(rnd[p][s] for s in seeds)) / se([d[p][s] for s in seeds]) for p in params] if rnd else []
        paired = ""
        if v == "mirror_policy":
            rec = by[(setting, "plain")]
            diffs = [[d[p][s] - rec[p][s] for s in seeds] for p in params]
            paired = " / ".join(f"{st.mean(x):+.1f} ({se(x):.1f}), {sum(y > 0 for y in x)}" for x in diffs)
        print(f"| {setting} | {v} | " + " | ".join(f"{m:.1f}" for m in means) + " | " + " / ".join(f"{m:.0f}" for m in med) + " | " + (" / ".join(f"{x:.1f}" for x in z) if z else "—") + f" | {paired} |")
