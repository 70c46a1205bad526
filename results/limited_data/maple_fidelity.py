"""Tables of the runs with MAPLE's settings (20/14 ensemble, value clip and penalty cap for MAPLE
and ReDM-o; sessions 10-11) next to the earlier 7/5, unclipped runs of the same seeds, data and
evaluation.

Input: the lines the run scripts append, `v10 ALGO SEED RETURN ELAPSED MAXRSS_KB` (session 10,
5000 transitions, binary d3b7599) or `TAG kSIZE ALGO SEED RETURN ELAPSED MAXRSS_KB HH:MM [cache]`
(session 11: TAG v11 = binary 98a822a, v11b = 4f9e458, which shares the ensemble fit and reseeds
after it); ELAPSED as /usr/bin/time prints it. Usage:
    python3 maple_fidelity.py TASK SIZE RESULTS.txt... > table.md
also writes <task>_random_<size>_maple_fidelity.csv next to this file."""
import csv, os, statistics as st, sys

task, size, results = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
here = os.path.dirname(os.path.abspath(__file__))
ref = {"hopper": (-20.272305, 3234.3), "halfcheetah": (-280.178953, 12135.0)}[task]
score = lambda r: (r - ref[0]) / (ref[1] - ref[0]) * 100
binary = {"v10": "d3b7599", "v11": "98a822a", "v11b": "4f9e458"}
def seconds(x):
    p = [float(v) for v in x.split(":")]
    return round(p[-1] + 60 * p[-2] + (3600 * p[-3] if len(p) > 2 else 0))
def rows_of(path):
    for line in open(path):
        f = line.split()
        if f and f[0] == "v10":
            yield dict(tag="v10", size=5000, algo=f[1], seed=int(f[2]), ret=float(f[3]), wall=f[4], rss=f[5], cache="")
        elif f and f[0] in binary:
            yield dict(tag=f[0], size=int(f[1][1:]), algo=f[2], seed=int(f[3]), ret=float(f[4]), wall=f[5], rss=f[6], cache=f[8].split(":")[-1].strip('"') if len(f) > 8 else "")
old = {}
for r in csv.DictReader(open(f"{here}/{task}_random_{size}_seeds.csv")):
    old[(r.get("algorithm") or r["algo"], int(r["seed"]))] = float(r["return"])
new = {}
out = ["algorithm,seed,return,score,train_s,peak_rss_mib,binary,ensemble"]
for path in results:
    for r in rows_of(path):
        if r["size"] != size:
            continue
        new[(r["algo"], r["seed"])] = r["ret"]
        out.append(f"{r['algo']},{r['seed']},{r['ret']},{score(r['ret'])},{seconds(r['wall'])},{round(int(r['rss']) / 1024)},{binary[r['tag']]},{r['cache'] or 'fitted'}")
open(f"{here}/{task}_random_{size}_maple_fidelity.csv", "w").write("\n".join(out) + "\n")
seeds = sorted({s for _, s in new} | {s for _, s in old})
def line(name, table, a):
    v = [table.get((a, s)) for s in seeds]
    x = [score(r) for r in v if r is not None]
    cells = " | ".join("—" if r is None else f"{r:.1f} ({score(r):.1f})" for r in v)
    tail = f"{st.mean(x):.1f} ± {st.stdev(x):.1f} (SE {st.stdev(x) / len(x) ** 0.5:.1f})" if len(x) > 1 else (f"{x[0]:.1f}" if x else "—")
    return f"| {name} | {cells} | {tail} (n = {len(x)}) |"
print("| algorithm | " + " | ".join(f"seed {s}" for s in seeds) + " | score mean ± std (SE) |")
print("|---|" + "---|" * len(seeds) + "---|")
for a in ["redm-o", "maple"]:
    print(line(f"{a}, 20/14 + clips", new, a))
    print(line(f"{a}, 7/5 unclipped (before)", old, a))
for a in ["mopo", "td3bc"]:
    print(line(f"{a} (unchanged code)", old, a))
