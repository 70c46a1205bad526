"""Tables of the session-10 runs (MAPLE's 20/14 ensemble, value clip and penalty cap for MAPLE and
ReDM-o) next to the earlier 7/5, unclipped runs of the same seeds, data and evaluation.

Input: lines `v10 ALGO SEED RETURN ELAPSED MAXRSS_KB` (what the run scripts append; ELAPSED as
/usr/bin/time prints it). Usage: python3 maple_fidelity.py TASK RESULTS.txt > table.md; also
writes <task>_random_5000_maple_fidelity.csv next to this file."""
import csv, os, statistics as st, sys

task, results = sys.argv[1], sys.argv[2]
here = os.path.dirname(os.path.abspath(__file__))
ref = {"hopper": (-20.272305, 3234.3), "halfcheetah": (-280.178953, 12135.0)}[task]
score = lambda r: (r - ref[0]) / (ref[1] - ref[0]) * 100
def seconds(x):
    p = [float(v) for v in x.split(":")]
    return round(p[-1] + 60 * p[-2] + (3600 * p[-3] if len(p) > 2 else 0))
old = {(r["algorithm"], int(r["seed"])): float(r["return"]) for r in csv.DictReader(open(f"{here}/{task}_random_5000_seeds.csv"))}
new = {}
rows = ["algorithm,seed,return,score,train_s,peak_rss_mib"]
for line in open(results):
    tag, a, s, r, w, m = line.split()
    if tag != "v10":
        continue
    new[(a, int(s))] = float(r)
    rows.append(f"{a},{s},{r},{score(float(r))},{seconds(w)},{round(int(m) / 1024)}")
open(f"{here}/{task}_random_5000_maple_fidelity.csv", "w").write("\n".join(rows) + "\n")
seeds = sorted({s for _, s in new})
def line(name, table, a):
    v = [table.get((a, s)) for s in seeds]
    x = [score(r) for r in v if r is not None]
    cells = " | ".join("—" if r is None else f"{r:.1f} ({score(r):.1f})" for r in v)
    tail = f"{st.mean(x):.1f} ± {st.stdev(x):.1f} (SE {st.stdev(x) / len(x) ** 0.5:.1f})" if len(x) > 1 else (f"{x[0]:.1f}" if x else "—")
    return f"| {name} | {cells} | {tail} (n = {len(x)}) |"
print("| algorithm | " + " | ".join(f"seed {s}" for s in seeds) + " | score mean ± std (SE) |")
print("|---|" + "---|" * len(seeds) + "---|")
for a in ["redm-o", "maple"]:
    print(line(f"{a}, 20/14 + clips (session 10)", new, a))
    print(line(f"{a}, 7/5 unclipped (before)", old, a))
for a in ["mopo", "td3bc"]:
    print(line(f"{a} (unchanged code)", old, a))
