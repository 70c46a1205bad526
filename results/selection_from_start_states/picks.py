"""Per run: the iteration each selection score picks, the real return there (iteration.csv, 5
episodes at dt 0.2), the last and the best iteration's, and the correlation of score and real
return over the iterations.

`python3 picks.py` (from this folder; reads iterations/<run>.csv and selection/<run>.<tag>.csv)."""
import csv, glob, math, os

def col(path, key):
    return [float(r[key]) for r in csv.DictReader(open(path))]

def corr(x, y):
    mx, my = sum(x) / len(x), sum(y) / len(y)
    sxy = sum((a - mx) * (b - my) for a, b in zip(x, y))
    sx, sy = math.sqrt(sum((a - mx) ** 2 for a in x)), math.sqrt(sum((b - my) ** 2 for b in y))
    return sxy / (sx * sy) if sx > 0 and sy > 0 else float("nan")

print("| run | score | picked iteration | real there | last | best real (iteration) | corr(score, real) |")
print("|---|---|---|---|---|---|---|")
for path in sorted(glob.glob("selection/*.csv")):
    run, tag = os.path.basename(path)[:-4].rsplit(".", 1)
    real = col(f"iterations/{run}.csv", "real_return_mean")
    score = col(path, "final_set_return_mean")[: len(real)]
    k = max(range(len(score)), key=lambda i: score[i])
    b = max(range(len(real)), key=lambda i: real[i])
    print(f"| {run} | {tag} | {k + 1} | {real[k]:.0f} | {real[-1]:.0f} | {real[b]:.0f} ({b + 1}) | {corr(score, real[: len(score)]):.2f} |")
