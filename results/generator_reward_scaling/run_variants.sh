#!/usr/bin/env bash
# Variants of the zero-data runs in this folder, one `redm train` + `redm eval` per (variant, seed).
# TASK=mountain-car (default): configs/mountain_car.toml with the fixed rehearsal starts (a671304),
#   evaluated at coefs 2.0-4.0, eval seed 0. SCHEDULE=short (default: E_model 60 / E_policy 10 /
#   6 iterations) or table2 (the config's 200 / 20 / 25).
# TASK=inverted-pendulum: configs/inverted_pendulum_kinematic.toml with redm.mirror_actions (its own
#   short schedule, 10 iterations), evaluated at gravities 0.5-1.5, eval seed 20000 + seed (the
#   episodes of `redm experiment zero-data`).
# TASK=acrobot: configs/acrobot_random_models.toml with redm.ablation = "none" (generated candidates
#   under the M^random config's priors, session 33), evaluated at dt 0.15-0.4, eval seed 20000 + seed.
# TASK=mountain-car SCHEDULE=ip-priors: results/zero_data_probes_s9/mc_gen.toml (the InvertedPendulum
#   priors, 10 iterations, best-in-candidates), evaluated at coefs 2.0-4.0, eval seed = seed.
# Variants: norm (the config as shipped, reward scaling on), rc5 (redm.rc_horizon = 5), best
# (redm.final_policy = "best-in-candidates"), ph20 (redm.planner_horizon = 20, the rollout horizon H),
# ph20l (ph20 with lambda 0.05: lambda x 20-step r^e on the scale lambda 0.2 x 5-step r^e had), std
# (encoder.standardize_inputs = true: the context features standardised), kl (redm.generator.lr = 1e-4
# and redm.generator.target_kl = 0.02 without an adaptive rate: generation's PPO within its trust
# region, session 33), adaptive (redm.generator.lr = 1e-3 as the start of
# redm.generator.desired_kl = 0.01's adaptive rate, target_kl as configured; session 34), kl-s34
# (kl rerun in session 34 on another machine), avg / avg1 (sac.average_tau = 0.005 / 0.001: the
# deployed policy is a Polyak average of the actor and encoder weights; training is unchanged, session 42),
# regret (redm.objective = "regret" with lambda 1: the model earns the best of N random H-step
# trajectories' return minus the policy's, both as its PPO experience; session 43), mix / regret-mix
# (redm.policy_task_starts = 0.5: half the policy's rehearsal rollouts start from the real start
# state; regret-mix on top of regret; session 55).
# Every evaluation is 10 episodes. JOBS lists "variant seed" pairs (default norm and rc5 x 0-4).
# Two workers share a job queue; every finished job appends its rows to runs_pending.csv and its
# iteration.csv to iterations/, so a cut-off keeps what finished.
#   [TASK=inverted-pendulum] [SCHEDULE=table2] [JOBS="rc5 0,rc5 1"] bash results/generator_reward_scaling/run_variants.sh RUNS_DIR [WORKERS]
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd); root=$(cd "$here/../.." && pwd)
runs=${1:?runs dir}; workers=${2:-2}
mkdir -p "$runs"; queue="$runs/queue"; lock="$runs/lock"
task=${TASK:-mountain-car}; schedule=${SCHEDULE:-short}
case $task/$schedule in
  mountain-car/short) sched=(--set redm.e_model=60 --set redm.e_policy=10 --set redm.e_total=6)
    setting="mountain-car, E_model 60 / E_policy 10 / 6 iterations, fixed starts";;
  # The shipped config's planner horizon became 20 in session 27; the earlier table2 runs (planner 5)
  # keep their own label and files (mc_fixed_starts_table2_{norm,rc5}_*).
  mountain-car/table2) sched=(); setting="mountain-car, Table 2 (configs/mountain_car.toml as shipped, planner_horizon 20), fixed starts";;
  mountain-car/ip-priors) sched=()
    setting="mountain-car, the InvertedPendulum priors (results/zero_data_probes_s9/mc_gen.toml: gain, kinematic, mirror; 10 iterations, best-in-candidates), session 33";;
  inverted-pendulum/short) sched=(--set redm.mirror_actions=true)
    setting="inverted-pendulum, kinematic + mirror (configs/inverted_pendulum_kinematic.toml)";;
  acrobot/short) sched=(--set 'redm.ablation="none"')
    setting="acrobot, generated candidates + the M^random config's priors (configs/acrobot_random_models.toml, redm.ablation none), 10 iterations, session 33";;
  *) echo "TASK/SCHEDULE must be mountain-car/short, mountain-car/table2, mountain-car/ip-priors, inverted-pendulum/short or acrobot/short, not $task/$schedule" >&2; exit 2;;
esac
case $task in
  mountain-car) config=configs/mountain_car.toml; params=(2.0 2.5 3.0 3.5 4.0); eval_base=0; tag=mc_fixed_starts_$schedule
    [ "$schedule" = table2 ] && tag=mc_fixed_starts_table2_ph20_shipped
    [ "$schedule" = ip-priors ] && config=results/zero_data_probes_s9/mc_gen.toml && tag=mc_ip_priors;;
  inverted-pendulum) config=configs/inverted_pendulum_kinematic.toml; params=(0.5 0.8 1.0 1.2 1.5); eval_base=20000; tag=ip_kinematic_mirror;;
  acrobot) config=configs/acrobot_random_models.toml; params=(0.15 0.2 0.25 0.3 0.4); eval_base=20000; tag=acrobot_generated;;
esac
[ -f "$queue" ] || if [ -n "${JOBS:-}" ]; then tr ',' '\n' <<< "$JOBS"; else for s in 0 1 2 3 4; do for v in norm rc5; do echo "$v $s"; done; done; fi > "$queue"
redm=${REDM:-$root/target/release/redm}
machine="$(grep -m1 'model name' /proc/cpuinfo | sed 's/.*: //;s/(R)//g;s/ Processor//') $(nproc)-core"
job() {
  local v=$1 s=$2 dir="$runs/$1_s$2" extra=()
  case $v in
    norm) ;;
    rc5) extra=(--set redm.rc_horizon=5);;
    best) extra=(--set 'redm.final_policy="best-in-candidates"');;
    ph20) extra=(--set redm.planner_horizon=20);;
    ph20l) extra=(--set redm.planner_horizon=20 --set redm.lambda=0.05);;
    std) extra=(--set encoder.standardize_inputs=true);;
    kl|kl-s34) extra=(--set redm.generator.lr=1e-4 --set redm.generator.target_kl=0.02)
      grep -q '^desired_kl' "$root/$config" && extra+=(--set redm.generator.desired_kl=);;
    adaptive) extra=(--set redm.generator.lr=1e-3 --set redm.generator.desired_kl=0.01);;
    avg) extra=(--set sac.average_tau=0.005);;
    avg1) extra=(--set sac.average_tau=0.001);;
    regret) extra=(--set 'redm.objective="regret"' --set redm.lambda=1.0);;
    mix) extra=(--set redm.policy_task_starts=0.5);;
    regret-mix) extra=(--set 'redm.objective="regret"' --set redm.lambda=1.0 --set redm.policy_task_starts=0.5);;
    *) echo "variant must be norm, rc5, best, ph20, ph20l, std, kl, kl-s34, adaptive, avg, avg1, regret, mix or regret-mix, not $v" >&2; return 1;;
  esac
  local t0=$SECONDS eval_seed=$((eval_base + s))
  "$redm" train --task "$task" --seed "$s" --threads 1 --config "$root/$config" \
    "${sched[@]}" --set eval.episodes=5 \
    --set "run.runs_dir=\"$dir\"" "${extra[@]}" > "$dir.train.log" 2>&1
  local train_s=$((SECONDS - t0)) run; run=$(ls -d "$dir/$task"/redm/*/ | head -1)
  # The commit the binary was built from (run.json), not the checkout's HEAD: REDM may be a copy.
  local bin; bin=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['redm_commit'][:7])" "$run/run.json")
  for p in "${params[@]}"; do
    "$redm" eval --policy "$run" --task "$task" --param "$p" --episodes 10 --seed "$eval_seed" --threads 1 --quiet --out "$dir.eval_$p.json"
    local ret; ret=$(python3 -c "import json,sys; print(round(json.load(open(sys.argv[1]))['result']['mean'],2))" "$dir.eval_$p.json")
    (flock 9; echo "\"$setting\",$v,$s,$p,$ret,$eval_seed,$train_s,$bin,$machine" >> "$here/runs_pending.csv") 9>"$lock"
  done
  cp "$run/iteration.csv" "$here/iterations/${tag}_${v}_seed$s.csv"
  [ "$s" = 0 ] && cp "$run/config.toml" "$here/iterations/${tag}_$v.config.toml"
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
