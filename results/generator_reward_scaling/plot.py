"""Mean ± SE over seeds per parameter, scaled vs raw generation rewards (and scaled with
rc_horizon 5, best-in-candidates or planner_horizon 20: variants "rc5", "best", "ph20"; "ph20l" adds λ 0.05), one panel per zero-data
setting of runs.csv, with the random policy's mean on the same episodes (variant "random") as a dashed line.

    python3 plot.py runs.csv figure.png
"""
import collections
import csv
import statistics as st
import sys
import textwrap

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

TASKS = ("mountain-car", "inverted-pendulum")
rows = list(csv.DictReader(open(sys.argv[1])))
by = collections.defaultdict(lambda: collections.defaultdict(list))
for r in rows:
    if r["setting"].startswith(TASKS):
        by[(r["setting"], r["variant"])][float(r["param"])].append(float(r["return"]))
settings = sorted({s for s, _ in by})
fig, axes = plt.subplots(1, len(settings), figsize=(5.5 * len(settings), 4))
for ax, s in zip(axes, settings):
    for v, colour, name in (("norm", "tab:blue", "scaled"), ("raw", "tab:gray", "raw"), ("rc5", "tab:orange", "scaled, rc_horizon 5"), ("best", "tab:green", "scaled, best-in-candidates"), ("ph20", "tab:red", "scaled, planner_horizon 20"), ("ph20l", "tab:purple", "scaled, planner_horizon 20, λ 0.05")):
        d = by.get((s, v))
        if not d:
            continue
        ps = sorted(d)
        m = [st.mean(d[p]) for p in ps]
        se = [st.stdev(d[p]) / len(d[p]) ** 0.5 if len(d[p]) > 1 else 0 for p in ps]
        ax.errorbar(ps, m, yerr=se, marker="o", capsize=3, color=colour, label=f"{name} (n = {len(d[ps[0]])})")
    task = next(t for t in TASKS if s.startswith(t))
    rnd = by.get((s, "random"), {})
    ax.plot(sorted(rnd), [st.mean(rnd[p]) for p in sorted(rnd)], "k--", label="random (same episodes)")
    ax.set_title(textwrap.fill(s, 60), fontsize=8)
    ax.set_xlabel("coef" if task == "mountain-car" else "gravity scale")
    ax.set_ylabel("final real return (mean ± SE over seeds)")
    ax.legend(fontsize=8)
fig.tight_layout()
fig.savefig(sys.argv[2], dpi=120)
