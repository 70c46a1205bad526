"""Which iteration would each candidate-set score keep, and what real return did that iteration's
policy have? `python3 pick.py scores.csv real_returns.csv` (scores: selection_scores.rs; real
returns: each run's iteration.csv, gravity 1.0, 10 episodes)."""
import csv, sys, statistics as st
from collections import defaultdict
rows = list(csv.DictReader(open(sys.argv[1])))
real = defaultdict(list)
for x in csv.DictReader(open(sys.argv[2])):
    real[x['run']].append(float(x['real_return_mean']))
score = defaultdict(dict)
for x in rows:
    score[(x['set'], int(x['horizon']))][(x['run'], int(x['snapshot']))] = (float(x['mean']), float(x['min']))
runs = sorted(real)
print(f"runs {len(runs)}: last {st.mean(real[r][-1] for r in runs):.1f}  oracle {st.mean(max(real[r]) for r in runs):.1f}  mean-over-iters {st.mean(st.mean(real[r]) for r in runs):.1f}")
def rank(v):
    s = sorted(range(len(v)), key=lambda i: v[i]); out=[0]*len(v)
    for k,i in enumerate(s): out[i]=k
    return out
def spearman(a,b):
    ra, rb = rank(a), rank(b)
    ma, mb = st.mean(ra), st.mean(rb)
    num = sum((x-ma)*(y-mb) for x,y in zip(ra,rb)); den = (sum((x-ma)**2 for x in ra)*sum((y-mb)**2 for y in rb))**0.5
    return num/den if den else 0
print("| set | horizon | score | real return of the pick, mean | median | Spearman(score, real) |\n|---|---|---|---|---|---|")
for key in sorted(score):
    for j, stat in enumerate(['mean', 'min']):
        picks, rhos = [], []
        for r in runs:
            s = [score[key][(r, k)][j] for k in range(1, len(real[r]) + 1)]
            k = max(range(len(s)), key=lambda i: (s[i], i))
            picks.append(real[r][k]); rhos.append(spearman(s, real[r]))
        print(f"| {key[0]} | {key[1]} | {stat} | {st.mean(picks):.1f} | {st.median(picks):.1f} | {st.mean(rhos):+.2f} |")
