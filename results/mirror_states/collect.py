"""runs.csv of this folder: per (setting, variant, seed, param) the mean return of 10 episodes
(seed 20000 + S). Settings with `redm.mirror_states` (session 58) and, for the paired comparison,
the same files without it (session 57's rows in ../mirror_policy/runs.csv: the same seeds, the
same machine for InvertedPendulum; Acrobot's runs with the key ran on another one, whose reruns of
the file without it are ACRO_BASE_DIR). Variant `mirror_policy`: deployed with sac.mirror_policy; `plain`: the same weights
without it; `random`: the random policy on the same episodes.

    python3 collect.py IP_EXPERIMENT_DIR IP_PLAIN_DIR ACRO_DIR ACRO_MIRROR_DIR BINARY \
        [ACRO_MACHINE ACRO_BASE_DIR] > runs.csv

IP_EXPERIMENT_DIR: the `redm experiment zero-data` directory (zero_data.csv, mirror deployment),
or an earlier runs.csv whose IP rows with the key are kept as they are (session 58's experiment
directory was lost with its machine: `cp runs.csv /tmp/old.csv` and pass /tmp/old.csv and `-`);
IP_PLAIN_DIR: eval_mirrored.sh's OUT/NAME/plain (`-`: none); ACRO_DIR: acrobot_runs.sh's folder (plain);
ACRO_MIRROR_DIR: eval_mirrored.sh's OUT/NAME/mirror of those runs (may be missing);
ACRO_MACHINE: where the Acrobot runs ran, when not the IP runs' machine (session 62: Zen 3);
ACRO_BASE_DIR: acrobot_runs.sh's folder of runs of the file without the key on that machine
(a check of how far the machine alone moves a seed).
"""
import csv
import json
import os
import sys

EXP, IP_PLAIN, ACRO, ACRO_MIRROR, BINARY = sys.argv[1:6]
HERE = os.path.dirname(os.path.abspath(__file__))
MACHINE = "AMD EPYC Zen-5 2-core"
ACRO_MACHINE = sys.argv[6] if len(sys.argv) > 6 else MACHINE
ACRO_BASE = sys.argv[7] if len(sys.argv) > 7 else "-"
IP_NEW = "IP configs/inverted_pendulum_symmetric.toml + redm.mirror_states"
ACRO_NEW = "Acrobot configs/acrobot_field.toml + redm.mirror_states"
ACRO_RERUN = "Acrobot configs/acrobot_field.toml (rerun on the Acrobot machine)"
# session 57's names of the same files without the key
BASE = {"IP semi-implicit + task starts 0.5 (section 6 of policy_task_starts)": "IP configs/inverted_pendulum_symmetric.toml",
        "Acrobot configs/acrobot_field.toml (policy_task_starts section 4)": "Acrobot configs/acrobot_field.toml"}
w = csv.writer(sys.stdout, lineterminator="\n")
w.writerow(["setting", "variant", "seed", "param", "return", "eval_seed", "binary", "machine"])
for r in csv.DictReader(open(f"{HERE}/../mirror_policy/runs.csv")):
    if r["setting"] in BASE:
        w.writerow([BASE[r["setting"]], r["variant"], r["seed"], r["param"], r["return"], r["eval_seed"], r["binary"], r["machine"]])
if os.path.isfile(EXP):
    for r in csv.DictReader(open(EXP)):
        if r["setting"] == IP_NEW:
            w.writerow([r[k] for k in ["setting", "variant", "seed", "param", "return", "eval_seed", "binary", "machine"]])
else:
    for r in csv.DictReader(open(f"{EXP}/zero_data.csv")):
        seeds, returns = r["seeds"].split(";"), r["redm_per_seed"].split(";")
        for s, ret in zip(seeds, returns):
            w.writerow([IP_NEW, "mirror_policy", s, f"{float(r['param']):g}", ret, 20000 + int(s), BINARY, MACHINE])


def evals(setting, variant, folder, name, machine=MACHINE):
    """Rows from eval JSONs: `name(seed)` lists a seed's files."""
    if not os.path.isdir(folder):
        return
    for s in range(100):
        for path in name(s):
            if not os.path.exists(path):
                continue
            e = json.load(open(path))
            assert e["seed"] == 20000 + s and e["result"]["episodes"] == 10, path
            w.writerow([setting, variant, s, f"{e['param']:g}", round(e["result"]["mean"], 1), e["seed"], BINARY, machine])


GRAV, DTS = ["0.5", "0.8", "1.0", "1.2", "1.5"], ["0.15", "0.2", "0.25", "0.3", "0.4"]
evals(IP_NEW, "plain", IP_PLAIN, lambda s: [f"{IP_PLAIN}/s{s}/eval_g{g}.json" for g in GRAV])
evals(ACRO_NEW, "plain", ACRO, lambda s: [f"{ACRO}/eval_s{s}_dt{d}.json" for d in DTS], ACRO_MACHINE)
evals(ACRO_NEW, "mirror_policy", ACRO_MIRROR, lambda s: [f"{ACRO_MIRROR}/s{s}/eval_g{d}.json" for d in DTS], ACRO_MACHINE)
evals(ACRO_RERUN, "plain", ACRO_BASE, lambda s: [f"{ACRO_BASE}/eval_s{s}_dt{d}.json" for d in DTS], ACRO_MACHINE)
