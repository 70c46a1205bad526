"""Real return per iteration (the runs' own evaluation after every iteration: InvertedPendulum 10
episodes at gravity 1.0, Acrobot 5 episodes at dt 0.2), mean over seeds and every seed, with and
without `redm.policy_task_starts = 0.5` (Acrobot also session 54's rerun on another CPU); writes curves.png and prints the means per iteration.

    python3 results/policy_task_starts/curves.py   (from the repository root)"""
import csv, glob, os, re
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt

HERE = os.path.dirname(os.path.abspath(__file__))
SETS = [  # (panel, label, glob of per-seed iteration.csv copies, colour)
    ("InvertedPendulum, kinematic + mirror + semi-implicit", "N(0, I) starts (session 48)", "../kinematic_semi_implicit/iterations/ip_semi_s[0-9]*.csv", "tab:gray"),
    ("InvertedPendulum, kinematic + mirror + semi-implicit", "half from the real start (policy_task_starts 0.5)", "iterations/ip_mix0.5_s[0-9]*.csv", "tab:blue"),
    ("Acrobot, filtered field set, H 100, 20 iterations", "N(0, I) starts (sessions 50-51)", "../selection_from_start_states/iterations/fieldolH100x20_s[0-9]*.csv", "tab:gray"),
    ("Acrobot, filtered field set, H 100, 20 iterations", "half from the real start (policy_task_starts 0.5)", "iterations/acrobot_mix0.5_s[0-9]*.csv", "tab:blue"),
    ("Acrobot, filtered field set, H 100, 20 iterations", "the same on a Zen-5 machine (session 54)", "iterations/acrobot_s54_mix0.5_s[0-9]*.csv", "tab:orange"),
]
panels = list(dict.fromkeys(p for p, _, _, _ in SETS))
fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4))
for panel, label, pattern, color in SETS:
    ax = axes[panels.index(panel)]
    curves = {}
    for path in sorted(glob.glob(os.path.join(HERE, pattern))):
        seed = int(re.search(r"_s(\d+)\.csv$", path).group(1))
        curves[seed] = [float(r["real_return_mean"]) for r in csv.DictReader(open(path))]
    n = min(len(c) for c in curves.values())
    mean = [sum(c[i] for c in curves.values()) / len(curves) for i in range(n)]
    for c in curves.values():
        ax.plot(range(1, n + 1), c[:n], color=color, alpha=0.2, lw=0.8)
    ax.plot(range(1, n + 1), mean, color=color, lw=2.2, label=f"{label}, mean of {len(curves)} seeds")
    ax.set_title(panel, fontsize=10)
    ax.set_xlabel("iteration")
    ax.set_ylabel("real return")
    ax.legend(fontsize=8)
    print(f"{panel} | {label} | seeds {sorted(curves)} | mean per iteration: " + " ".join(f"{m:.1f}" for m in mean))
fig.tight_layout()
fig.savefig(os.path.join(HERE, "curves.png"), dpi=110)
