#!/bin/bash
# Evaluates finished runs with the symmetric deployment (sac.mirror_policy) without retraining:
# with final_policy "last" training does not depend on the key, so a copy of a run whose
# config.toml gains `mirror_policy = true` under [sac] is the run that the key would have given.
#
#   eval_mirrored.sh TASK NAME 'RUNS/runs_s{S}/TASK/*/*/' SEEDS MODE [BIN]
#
# TASK inverted-pendulum (gravities 0.5-1.5) or acrobot (dt 0.15-0.4); MODE mirror or plain (the
# copy without the key, i.e. the policy as trained: it replays the recorded evaluations of runs
# made before the option). Writes
# OUT/NAME/MODE/sS/eval_gP.json (OUT=${OUT:-/tmp/mirror_policy}), 10 episodes per parameter, seed
# 20000 + S, one thread: the evaluation of results/policy_task_starts/ and results/ip_failure_modes/.
set -u
TASK=$1; NAME=$2; PAT=$3; SEEDS=$4; MODE=$5; BIN=${6:-/work/main/target/release/redm}; OUT=${OUT:-/tmp/mirror_policy}
case $TASK in
  inverted-pendulum) PARAMS="0.5 0.8 1.0 1.2 1.5" ;;
  acrobot) PARAMS="0.15 0.2 0.25 0.3 0.4" ;;
  *) echo "eval_mirrored.sh: task $TASK has no mirror (inverted-pendulum, acrobot)" >&2; exit 2 ;;
esac
source "$(dirname "$0")/../../scripts/env.sh" >/dev/null 2>&1
cd "$(dirname "$0")/../.."
for S in ${SEEDS//,/ }; do
  RUN=$(ls -d ${PAT//\{S\}/$S} | tail -1)
  C=$OUT/$NAME/$MODE/s$S; mkdir -p $C/checkpoints
  ln -sf $RUN/checkpoints/policy.safetensors $C/checkpoints/policy.safetensors
  if [ $MODE = mirror ]; then
    sed -e '/^mirror_policy = /d' -e 's/^average_tau = \(.*\)$/average_tau = \1\nmirror_policy = true/' $RUN/config.toml > $C/config.toml
  else
    sed '/^mirror_policy = /d' $RUN/config.toml > $C/config.toml
  fi
  for P in $PARAMS; do
    $BIN eval --policy $C --task $TASK --param $P --episodes 10 --seed $((20000+S)) --threads 1 --quiet --out $C/eval_g$P.json > $C/eval_g$P.log 2>&1
  done
done
