"""Could a statistic ReDM logs without the real env pick the best policy snapshot? (session 36)

For every seed of one variant in iterations/, each zero-data column of the per-iteration CSV is
compared with the real return measured at that iteration (run.param, eval.episodes episodes):
the Spearman rank correlation over iterations, and the real return of the iteration the column
ranks highest (among iterations 3 onwards, where the set holds several candidates), against the
final iteration's and the best one's (an oracle, which needs the real env).

Usage: python3 snapshot_selectors.py VARIANT   (e.g. ip_kinematic_mirror_adaptive); stdlib only.
"""
import csv
import glob
import sys

ZERO_DATA = ["model_return_mean", "model_return_min", "model_return_max", "policy_reward_in_new_model",
             "rc_mean", "re_mean", "model_reward_mean", "critic_loss", "actor_loss", "alpha"]


def ranks(v):
    order = sorted(range(len(v)), key=lambda i: v[i])
    r = [0.0] * len(v)
    for k, i in enumerate(order):
        r[i] = float(k)
    return r


def spearman(a, b):
    ra, rb = ranks(a), ranks(b)
    ma, mb = sum(ra) / len(ra), sum(rb) / len(rb)
    num = sum((x - ma) * (y - mb) for x, y in zip(ra, rb))
    den = (sum((x - ma) ** 2 for x in ra) * sum((y - mb) ** 2 for y in rb)) ** 0.5
    return num / den if den else 0.0


variant = sys.argv[1]
files = sorted(glob.glob(f"iterations/{variant}_seed[0-9]*.csv"))
files = [f for f in files if f[len(f"iterations/{variant}_seed"):-4].isdigit()]
if not files:
    sys.exit(f"no iterations/{variant}_seed<N>.csv files")
runs = [list(csv.DictReader(open(f))) for f in files]
real = [[float(r["real_return_mean"]) for r in rows] for rows in runs]
mean = lambda v: sum(v) / len(v)
print(f"{variant}: {len(runs)} seeds, {len(real[0])} iterations each; real return at the final iteration "
      f"{mean([r[-1] for r in real]):.1f}, at each seed's best iteration (oracle) {mean([max(r) for r in real]):.1f}\n")
print("| zero-data statistic | Spearman with the real return (mean over seeds) | real return of the iteration it ranks highest (mean) |")
print("|---|---|---|")
for col in ZERO_DATA:
    if col not in runs[0][0]:
        continue
    rho, picked = [], []
    for rows, r in zip(runs, real):
        v = [float(x[col]) for x in rows]
        rho.append(spearman(v, r))
        picked.append(r[max(range(2, len(v)), key=lambda i: v[i])])
    print(f"| `{col}` | {mean(rho):+.2f} | {mean(picked):.1f} |")
