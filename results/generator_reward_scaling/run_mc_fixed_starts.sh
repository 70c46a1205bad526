#!/usr/bin/env bash
# MountainCar with the fixed rehearsal starts (a671304): variants norm (configs/mountain_car.toml
# as shipped, reward scaling on), rc5 (redm.rc_horizon = 5), best (redm.final_policy =
# "best-in-candidates") and ph20 (redm.planner_horizon = 20, the rollout horizon H), each evaluated at coefs 2.0-4.0 for
# 10 episodes (eval seed 0). SCHEDULE=short (default: E_model 60 / E_policy 10 / 6 iterations) or
# table2 (the config's 200 / 20 / 25); JOBS lists "variant seed" pairs, default norm and rc5 x 0-4.
# Two workers share a job queue; every finished job appends its rows to runs_pending.csv and its
# iteration.csv to iterations/, so a cut-off keeps what finished.
#   [SCHEDULE=table2] [JOBS="rc5 0,rc5 1"] bash results/generator_reward_scaling/run_mc_fixed_starts.sh RUNS_DIR [WORKERS]
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd); root=$(cd "$here/../.." && pwd)
runs=${1:?runs dir}; workers=${2:-2}
mkdir -p "$runs"; queue="$runs/queue"; lock="$runs/lock"
schedule=${SCHEDULE:-short}
case $schedule in
  short) sched=(--set redm.e_model=60 --set redm.e_policy=10 --set redm.e_total=6)
         setting="mountain-car, E_model 60 / E_policy 10 / 6 iterations, fixed starts";;
  table2) sched=(); setting="mountain-car, Table 2 (configs/mountain_car.toml), fixed starts";;
  *) echo "SCHEDULE must be short or table2, not $schedule" >&2; exit 2;;
esac
[ -f "$queue" ] || if [ -n "${JOBS:-}" ]; then tr ',' '\n' <<< "$JOBS"; else for s in 0 1 2 3 4; do for v in norm rc5; do echo "$v $s"; done; done; fi > "$queue"
redm="$root/target/release/redm"; bin=$(git -C "$root" rev-parse --short HEAD)
machine="$(grep -m1 'model name' /proc/cpuinfo | sed 's/.*: //;s/(R)//g;s/ Processor//') $(nproc)-core"
job() {
  local v=$1 s=$2 dir="$runs/$1_s$2" extra=()
  case $v in
    norm) ;;
    rc5) extra=(--set redm.rc_horizon=5);;
    best) extra=(--set 'redm.final_policy="best-in-candidates"');;
    ph20) extra=(--set redm.planner_horizon=20);;
    *) echo "variant must be norm, rc5, best or ph20, not $v" >&2; return 1;;
  esac
  local t0=$SECONDS
  "$redm" train --task mountain-car --seed "$s" --threads 1 --config "$root/configs/mountain_car.toml" \
    "${sched[@]}" --set eval.episodes=5 \
    --set "run.runs_dir=\"$dir\"" "${extra[@]}" > "$dir.train.log" 2>&1
  local train_s=$((SECONDS - t0)) run; run=$(ls -d "$dir"/mountain-car/redm/*/ | head -1)
  for p in 2.0 2.5 3.0 3.5 4.0; do
    "$redm" eval --policy "$run" --task mountain-car --param "$p" --episodes 10 --seed 0 --threads 1 --quiet --out "$dir.eval_$p.json"
    local ret; ret=$(python3 -c "import json,sys; print(round(json.load(open(sys.argv[1]))['result']['mean'],2))" "$dir.eval_$p.json")
    (flock 9; echo "\"$setting\",$v,$s,$p,$ret,0,$train_s,$bin,$machine" >> "$here/runs_pending.csv") 9>"$lock"
  done
  cp "$run/iteration.csv" "$here/iterations/mc_fixed_starts_${schedule}_${v}_seed$s.csv"
  [ "$s" = 0 ] && cp "$run/config.toml" "$here/iterations/mc_fixed_starts_${schedule}_$v.config.toml"
  return 0
}
worker() {
  while true; do
    local line
    line=$( (flock 9; l=$(head -1 "$queue"); [ -n "$l" ] && sed -i 1d "$queue"; echo "$l") 9>"$lock")
    [ -z "$line" ] && return 0
    job $line || echo "job $line failed" >&2
  done
}
for i in $(seq "$workers"); do worker & done
wait
