"""Draws a PNG line plot from a JSON spec (used by redm for learning curves and error curves).

Spec: {"title": str, "size": [w, h] inches (optional), "xlabel": str, "ylabel": str, "logx": bool (optional), "logy": bool (optional),
       "series": [{"label": str, "x": [...], "y": [...], "yerr": [...] (optional)}]}
Usage: python scripts/plot.py SPEC.json OUT.png
"""

import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402


def main():
    spec_path, out = sys.argv[1], sys.argv[2]
    with open(spec_path) as f:
        spec = json.load(f)
    fig, ax = plt.subplots(figsize=spec.get("size", (6.4, 4.0)), dpi=120)
    for s in spec["series"]:
        (line,) = ax.plot(s["x"], s["y"], label=s.get("label"), marker="o" if len(s["x"]) <= 25 else None, ms=3)
        if s.get("yerr"):
            lo = [y - e for y, e in zip(s["y"], s["yerr"])]
            hi = [y + e for y, e in zip(s["y"], s["yerr"])]
            ax.fill_between(s["x"], lo, hi, color=line.get_color(), alpha=0.2)
    xs = [x for s in spec["series"] for x in s["x"]]
    if xs and all(float(x).is_integer() for x in xs) and not spec.get("logx"):
        # Iterations, epochs, episodes: no fractional ticks.
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    if spec.get("logx"):
        ax.set_xscale("log")
    if spec.get("logy"):
        ax.set_yscale("log")
    ax.set_title(spec.get("title", ""))
    ax.set_xlabel(spec.get("xlabel", ""))
    ax.set_ylabel(spec.get("ylabel", ""))
    ax.grid(alpha=0.3)
    if any(s.get("label") for s in spec["series"]):
        ax.legend()
    fig.tight_layout()
    fig.savefig(out)


if __name__ == "__main__":
    main()
