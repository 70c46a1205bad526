"""Markdown table of a mismatch CSV (paper Table 5 layout): D4RL-normalised score per evaluation
gravity, matched (1.0) and mismatched (mean of 0.5 and 1.5), mean ± std over the seeds present.

usage: python3 table.py ROWS.csv [ROWS.csv ...]   (columns task,data,algo,seed,eval_gravity,return,score,…)
"""
import csv, statistics, sys
from collections import defaultdict

runs = defaultdict(dict)  # (task, data, algo) -> seed -> gravity -> score
for path in sys.argv[1:]:
    for r in csv.DictReader(open(path)):
        runs[(r['task'], r['data'], r['algo'])].setdefault(r['seed'], {})[float(r['eval_gravity'])] = float(r['score'])

def cell(vals):
    return f'{vals[0]:.1f}' if len(vals) == 1 else f'{statistics.mean(vals):.1f} ± {statistics.stdev(vals):.1f}'

print('| data | algorithm | seeds | gravity 0.5 | 1.0 | 1.5 | matched | mismatched |\n|---|---|---|---|---|---|---|---|')
order = {'redm-o': 0, 'maple': 1, 'mopo': 2, 'td3bc': 3}
for (task, data, algo), seeds in sorted(runs.items(), key=lambda kv: (kv[0][0], kv[0][1], order.get(kv[0][2], 9))):
    per = lambda f: [f(g) for g in seeds.values()]
    cols = [cell(per(lambda g, x=x: g[x])) for x in (0.5, 1.0, 1.5)]
    mism = cell(per(lambda g: (g[0.5] + g[1.5]) / 2))
    print(f'| {task}-{data} | {algo} | {",".join(seeds)} | {" | ".join(cols)} | {cols[1]} | {mism} |')
