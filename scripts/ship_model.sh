#!/usr/bin/env bash
# Copies a finished `redm train` run into models/NAME and writes its model card: real returns of
# the exported policy.pt per parameter value and evaluation seed (redm eval, deterministic), the
# random policy's on the same seeds, training time and the exact command that trained it.
#   bash scripts/ship_model.sh RUN_DIR NAME "COMMAND THAT TRAINED IT" [EPISODES] [SEEDS...]
# (REDM_MODELS_DIR=DIR writes DIR/NAME instead of models/NAME, e.g. to evaluate a run only.)
set -euo pipefail
run=${1:?run dir}; name=${2:?model name}; cmd=${3:?training command}; episodes=${4:-10}
shift $(( $# < 4 ? $# : 4 )); seeds=("$@"); if [ ${#seeds[@]} -eq 0 ]; then seeds=(0 1 2); fi
root=$(cd "$(dirname "$0")/.." && pwd)
source "$root/scripts/env.sh"
redm="$root/target/release/redm"
[ -f "$run/export/policy.pt" ] || "$redm" export "$run" --quiet
task=$(python -c "import tomllib,sys;print(tomllib.load(open(sys.argv[1],'rb'))['run']['task'])" "$run/config.toml")
out="${REDM_MODELS_DIR:-$root/models}/$name"; mkdir -p "$out"
cp "$run/export/policy.pt" "$run/export/policy.json" "$run/config.toml" "$out/"
params=$("$redm" envs | python -c "
import sys
for line in sys.stdin:
    if line.split() and line.split()[0] == sys.argv[1]:
        print(' '.join(line.replace(',', ' ').split()[8:])); break" "$task")
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
for p in $params; do for s in "${seeds[@]}"; do for pol in "$out/policy.pt" random; do
  tag=$([ "$pol" = random ] && echo random || echo policy)
  "$redm" eval --policy "$pol" --task "$task" --param "$p" --episodes "$episodes" --seed "$s" --quiet \
      --set run.runs_dir="$tmp/runs" --out "$tmp/${tag}_${p}_${s}.json" >/dev/null
done; done; done
python - "$run" "$out" "$task" "$cmd" "$episodes" "$tmp" "${seeds[*]}" $params <<'PY'
import json, sys, statistics as st, pathlib, csv
run, out, task, cmd, episodes, tmp, seeds, *params = sys.argv[1:]
seeds = seeds.split()
rows = list(csv.DictReader(open(f"{run}/iteration.csv")))
wall = float(rows[-1]["wall_s"]); peak = rows[-1].get("peak_rss_mib")
peak = f"{float(peak):.0f}" if peak else "n/a"
res = lambda tag, p, s: json.load(open(f"{tmp}/{tag}_{p}_{s}.json"))
def ms(xs): return f"{st.mean(xs):.1f} ± {st.pstdev(xs):.1f}"
import tomllib
resolved = tomllib.load(open(f"{run}/config.toml", "rb"))
redm_cfg = resolved.get("redm", {})
threads = resolved.get("run", {}).get("threads", 0)
threads = "all cores' LibTorch threads" if threads == 0 else f"{threads} LibTorch thread{'s' if threads > 1 else ''}"
kind = {"random-models": ("the M^random ablation (zero data)", "random candidate models (no generation)"),
        "no-diversity": ("ReDM without diversity (zero data)", "generated candidate models"),
        "no-eligibility": ("ReDM without eligibility (zero data)", "generated candidate models")}.get(
        redm_cfg.get("ablation", "none"), ("ReDM (zero data)", "generated candidate models"))
lines = [f"# `{pathlib.Path(out).name}`: {kind[0]} on {task}", "",
         f"Trained only on {kind[1]}; the real environment was used for the progress",
         "numbers in iteration.csv, never for training. Load it with `redm eval --policy",
         f"models/{pathlib.Path(out).name}/policy.pt --task {task} --param P`, or in Python with",
         "`scripts/redm_policy.py` (`RedmPolicy`).", "",
         "Trained with:", "", "```", cmd, "```", "",
         f"Training wall time {wall:.0f} s, peak RSS {peak} MiB (2-core machine, {threads}); {len(rows)} iterations",
         f"(candidate models). The resolved config is `config.toml` here.", "",
         f"## Real returns (deterministic policy, {episodes} episodes per evaluation seed)", "",
         "| parameter | " + " | ".join(f"seed {s}" for s in seeds) + " | mean ± std over seeds | random policy |",
         "|---" * (len(seeds) + 3) + "|"]
for p in params:
    pol = [res("policy", p, s)["result"]["mean"] for s in seeds]
    rnd = [res("random", p, s)["result"]["mean"] for s in seeds]
    lines.append(f"| {p} | " + " | ".join(f"{x:.1f}" for x in pol) + f" | {ms(pol)} | {ms(rnd)} |")
lines += ["", "Per-iteration progress of the training run (real return at the default parameter):", "",
          "| iteration | real return |", "|---|---|"] + [f"| {r['iteration']} | {r.get('real_return_mean','')} |" for r in rows]
open(f"{out}/MODEL_CARD.md", "w").write("\n".join(lines) + "\n")
print(f"wrote {out}/MODEL_CARD.md")
PY
