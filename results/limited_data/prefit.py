"""Table of the candidate pre-fit comparison (sessions 11-13): ReDM-o with its candidates pre-fitted
5 NLL epochs (`offline.pretrain_epochs = 5`) or until the early-stopping rule stops the fit
(`pretrain_epochs = 200`), and the session-13 probes (longer ensemble patience, alpha* = 0), next to
MAPLE on the same ensembles, data and evaluation.

Input: a CSV with the columns variant,algorithm,seed,return,score,train_s,peak_rss_mib,binary,ensemble
(one row per run; `variant` names the override). Usage:
    python3 prefit.py halfcheetah_random_5000_prefit.csv > table.md"""
import csv, statistics as st, sys

rows = list(csv.DictReader(open(sys.argv[1])))
variants = list(dict.fromkeys(r["variant"] for r in rows))
seeds = sorted({int(r["seed"]) for r in rows})
score = {(r["variant"], int(r["seed"])): float(r["score"]) for r in rows}
ret = {(r["variant"], int(r["seed"])): float(r["return"]) for r in rows}
def stats(x):
    return f"{st.mean(x):.1f} ± {st.stdev(x):.1f} (SE {st.stdev(x) / len(x) ** 0.5:.1f})" if len(x) > 1 else (f"{x[0]:.1f}" if x else "—")
print("| variant | " + " | ".join(f"seed {s}" for s in seeds) + " | score mean ± std (SE) |")
print("|---|" + "---|" * len(seeds) + "---|")
for v in variants:
    cells = " | ".join(f"{ret[v, s]:.1f} ({score[v, s]:.1f})" if (v, s) in score else "—" for s in seeds)
    x = [score[v, s] for s in seeds if (v, s) in score]
    print(f"| {v} | {cells} | {stats(x)} (n = {len(x)}) |")
# Paired differences between every two variants, on the seeds both ran.
print()
for i, v in enumerate(variants):
    for w in variants[i + 1:]:
        d = [score[v, s] - score[w, s] for s in seeds if (v, s) in score and (w, s) in score]
        print(f"- {v} − {w}: {stats(d)} score points paired, ahead on {sum(x > 0 for x in d)} of {len(d)} seeds")
