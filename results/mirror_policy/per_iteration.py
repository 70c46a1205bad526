"""Real return per iteration (iteration.csv's real_return_mean at the run's own parameter, gravity
1.0), mean over seeds, for runs deployed with sac.mirror_policy against the same runs' recorded
evaluations without it: does the symmetric deployment help at every iteration or only the last?

    python3 per_iteration.py 'MIRRORED/seed_{S}/iteration.csv' 'PLAIN/runs_s{S}/*/*/*/iteration.csv' 0,...,9
"""
import csv
import glob
import statistics as st
import sys

mirrored, plain, seeds = sys.argv[1], sys.argv[2], [int(s) for s in sys.argv[3].split(",")]


def curve(pattern, s):
    path = glob.glob(pattern.replace("{S}", str(s)))[0]
    return [float(r["real_return_mean"]) for r in csv.DictReader(open(path))]


m = {s: curve(mirrored, s) for s in seeds}
p = {s: curve(plain, s) for s in seeds}
n = min(len(m[s]) for s in seeds)
print("| iteration | with mirror_policy (mean over seeds) | without | seeds higher with |")
print("|---|---|---|---|")
higher = 0
for i in range(n):
    a, b = [m[s][i] for s in seeds], [p[s][i] for s in seeds]
    k = sum(x > y for x, y in zip(a, b))
    higher += k
    print(f"| {i + 1} | {st.mean(a):.1f} | {st.mean(b):.1f} | {k} / {len(seeds)} |")
print(f"\n{higher} of {n * len(seeds)} (seed, iteration) pairs higher with the option.")
