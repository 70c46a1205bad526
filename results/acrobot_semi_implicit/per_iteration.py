"""Mean real return per iteration over seeds (iteration.csv's `real_return_mean`, 5 episodes at
dt 0.2 after each iteration), per variant, and the number of seeds better than -450 there.

`python3 per_iteration.py NAME=GLOB [NAME=GLOB ...]`, each GLOB matching one iteration CSV per seed."""
import csv, glob, sys

for arg in sys.argv[1:]:
    name, pattern = arg.split("=", 1)
    runs = [[float(r["real_return_mean"]) for r in csv.DictReader(open(f))] for f in sorted(glob.glob(pattern))]
    n = min(map(len, runs))
    means = [sum(r[i] for r in runs) / len(runs) for i in range(n)]
    good = [sum(r[i] > -450 for r in runs) for i in range(n)]
    late = [x for r in runs for x in r[2:n]]
    print(f"{name} ({len(runs)} seeds): per iteration " + " ".join(f"{m:.0f}" for m in means)
          + f"; seeds better than -450: " + " ".join(map(str, good))
          + f"; iterations 3-{n} pooled: {sum(late) / len(late):.1f}, {sum(x > -450 for x in late)} of {len(late)} better than -450")
