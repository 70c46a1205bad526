"""runs.csv of this folder. Variant `plain`: a setting's runs deployed without sac.mirror_policy
(for finished runs their recorded evaluation, the rows in results/policy_task_starts/ and
results/ip_failure_modes/), `mirror_policy`: the same runs deployed with it (eval_mirrored.sh's
folder OUT/NAME/mirror/sS/eval_gP.json), `random`: the random policy on the same episodes
(results/policy_task_starts/ip_runs.csv for seeds 0-9). The fresh runs of
configs/inverted_pendulum_symmetric.toml (FRESH/VARIANT/{eval,plain,random}_sS_gG.json, written by
fresh_runs.sh) give all three.

    python3 collect.py OUT FRESH BINARY > runs.csv
"""
import csv
import json
import os
import sys

OUT, FRESH, BINARY = sys.argv[1], sys.argv[2], sys.argv[3]
R = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
IP = "inverted-pendulum, kinematic + mirror (configs/inverted_pendulum_kinematic.toml)"
# name in OUT -> (setting shown, csv with the recorded rows, its variant)
SETS = {
    "s55": ("IP semi-implicit + task starts 0.5 (section 6 of policy_task_starts)", "policy_task_starts/ip_runs.csv", "semi-implicit + task starts 0.5, Zen 5"),
    "h50": ("IP the same + H 50 (ip_failure_modes section 6)", "ip_failure_modes/runs.csv", "semi-implicit + task starts 0.5 + H 50, Zen 5"),
    "nodrift": ("IP the same + model_free_drift false (ip_failure_modes section 7)", "ip_failure_modes/runs.csv", "semi-implicit + task starts 0.5 + model_free_drift false, Zen 5"),
    "ol": ("IP the same + open_loop_steps 100 (ip_failure_modes section 4)", "ip_failure_modes/runs.csv", "semi-implicit + task starts 0.5 + open_loop_steps 100, Zen 5"),
    "rail": ("IP the same + rail end terminal patch (ip_failure_modes section 3)", "ip_failure_modes/runs.csv", "semi-implicit + task starts 0.5 + rail end terminal (REDM_RAIL patch), Zen 5"),
    "acro54": ("Acrobot configs/acrobot_field.toml (policy_task_starts section 4)", "policy_task_starts/acrobot_runs.csv", "s54.taskstarts0.5"),
}
w = csv.writer(sys.stdout, lineterminator="\n")
w.writerow(["setting", "variant", "seed", "param", "return", "eval_seed", "binary", "machine"])
machine = "AMD EPYC Zen-5 2-core"
random_rows = [r for r in csv.DictReader(open(f"{R}/policy_task_starts/ip_runs.csv")) if r["setting"] == IP and r["variant"] == "random"]
for name, (setting, path, variant) in SETS.items():
    if not os.path.isdir(f"{OUT}/{name}/mirror"):
        continue
    # acrobot_runs.csv has no setting or binary column (session 54's binary 28e0659).
    recorded = [r for r in csv.DictReader(open(f"{R}/{path}")) if r["variant"] == variant and r.get("setting", IP) == IP]
    seeds = sorted({int(r["seed"]) for r in recorded})
    for r in recorded:
        w.writerow([setting, "plain", r["seed"], r.get("param", r.get("dt")), r["return"], r["eval_seed"], r.get("binary", "28e0659"), machine])
    for s in seeds:
        d = f"{OUT}/{name}/mirror/s{s}"
        for f in sorted(os.listdir(d)):
            if f.startswith("eval_g") and f.endswith(".json"):
                e = json.load(open(f"{d}/{f}"))
                assert e["seed"] == 20000 + s and e["result"]["episodes"] == 10, f
                w.writerow([setting, "mirror_policy", s, f"{e['param']:g}", round(e["result"]["mean"], 1), e["seed"], BINARY, machine])
    if not name.startswith("acro"):
        for r in random_rows:
            if int(r["seed"]) in seeds:
                w.writerow([setting, "random", r["seed"], r["param"], r["return"], r["eval_seed"], r["binary"], r["machine"]])

FRESH_SETS = {
    "h20": "IP configs/inverted_pendulum_symmetric.toml, fresh seeds",
    "h50": "IP configs/inverted_pendulum_symmetric.toml + H 50, fresh seeds",
}
for variant, setting in FRESH_SETS.items():
    d = f"{FRESH}/{variant}"
    if not os.path.isdir(d):
        continue
    for f in sorted(os.listdir(d)):
        kind, _, rest = f.partition("_s")
        if not f.endswith(".json") or kind not in ("eval", "plain", "random"):
            continue
        e = json.load(open(f"{d}/{f}"))
        s = e["seed"] - 20000
        assert e["result"]["episodes"] == 10, f
        name = {"eval": "mirror_policy", "plain": "plain", "random": "random"}[kind]
        w.writerow([setting, name, s, f"{e['param']:g}", round(e["result"]["mean"], 1), e["seed"], BINARY, machine])
