"""Mean real return per iteration over seeds (iteration.csv's `real_return_mean`, 5 episodes at
the default parameter after each iteration), per variant, and the number of seeds better than a
threshold there (`--above`, default -450: an Acrobot run that swings up).

`python3 per_iteration.py [--above X] NAME=GLOB [NAME=GLOB ...]`, each GLOB matching one iteration CSV per seed."""
import argparse, csv, glob

p = argparse.ArgumentParser()
p.add_argument("--above", type=float, default=-450.0)
p.add_argument("variants", nargs="+")
args = p.parse_args()
for arg in args.variants:
    name, pattern = arg.split("=", 1)
    runs = [[float(r["real_return_mean"]) for r in csv.DictReader(open(f))] for f in sorted(glob.glob(pattern))]
    n = min(map(len, runs))
    means = [sum(r[i] for r in runs) / len(runs) for i in range(n)]
    good = [sum(r[i] > args.above for r in runs) for i in range(n)]
    late = [x for r in runs for x in r[2:n]]
    print(f"{name} ({len(runs)} seeds): per iteration " + " ".join(f"{m:.0f}" for m in means)
          + f"; seeds better than {args.above:g}: " + " ".join(map(str, good))
          + f"; iterations 3-{n} pooled: {sum(late) / len(late):.1f}, {sum(x > args.above for x in late)} of {len(late)} better than {args.above:g}")
