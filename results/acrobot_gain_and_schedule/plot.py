"""figure.png: the real return after each iteration (5 episodes at dt 0.2, `real_return_mean`) of the
20-iteration runs, one thin line per seed and the mean over seeds, against the random policy.

`python results/acrobot_gain_and_schedule/plot.py` (redm's venv has matplotlib)"""
import csv, glob, os
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt

here = os.path.dirname(os.path.abspath(__file__))
files = sorted(glob.glob(os.path.join(here, "iterations", "*_e20.csv")))
curves = [[float(r["real_return_mean"]) for r in csv.DictReader(open(f))] for f in files]
fig, ax = plt.subplots(figsize=(7, 4))
for f, c in zip(files, curves):
    ax.plot(range(1, len(c) + 1), c, lw=0.8, alpha=0.5, label=os.path.basename(f).split("_")[2])
mean = [sum(c[i] for c in curves) / len(curves) for i in range(len(curves[0]))]
ax.plot(range(1, len(mean) + 1), mean, "k", lw=2.5, label="mean")
ax.axhline(-500, color="grey", ls="--", lw=1, label="random")
ax.axvline(10, color="grey", ls=":", lw=1)
ax.set_xlabel("iteration (candidates in the set); the shipped config stops at 10")
ax.set_ylabel("real return, dt 0.2")
ax.set_title(f"Acrobot M^random + priors, 20 iterations, {len(curves)} seeds")
ax.legend(fontsize=7, ncol=4, loc="upper left")
fig.tight_layout()
fig.savefig(os.path.join(here, "figure.png"), dpi=120)
