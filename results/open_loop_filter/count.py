"""Sorts the candidates of swing.py's JSON files by what succeeds from the real Acrobot's start
states (hanging at rest) within 100 steps of each candidate's mean:

- open-loop: a constant torque (+1, -1) or none reaches the goal from more than 10 % of the starts
  (what `redm.open_loop_steps = 100` rejects);
- real-like: every open-loop policy and random torque fail (<= 10 %), a pump (a = +-sign θ̇1 or
  +-sign θ̇2) succeeds from at least half (the real Acrobot at every dt: 0 / 0 / 0.12-1.00);
- inert: nothing here succeeds from half the starts, open-loop policies fail;
- other: open-loop policies fail, random torque succeeds from more than 10 %.

`python results/open_loop_filter/count.py results/open_loop_filter/swing_*.json`"""
import json, sys

PUMPS = ("pump2+", "pump2-", "pump1+", "pump1-")
for path in sys.argv[1:]:
    rows = json.load(open(path))["rows"]
    f = lambda r, k: r[k]["reached"]
    kinds = {"open-loop": 0, "real-like": 0, "inert": 0, "other": 0}
    for r in rows:
        if max(f(r, "const+"), f(r, "const-"), f(r, "zero")) > 0.1:
            kinds["open-loop"] += 1
        elif f(r, "random") > 0.1:
            kinds["other"] += 1
        elif max(f(r, k) for k in PUMPS) >= 0.5:
            kinds["real-like"] += 1
        else:
            kinds["inert"] += 1
    zero = sum(f(r, "zero") > 0.1 for r in rows)
    print(f"{path.split('/')[-1]:<32} {len(rows)} candidates: " + ", ".join(f"{k} {v}" for k, v in kinds.items()) + f" (the zero torque alone swings {zero} up)")
