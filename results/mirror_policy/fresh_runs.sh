#!/bin/bash
# Fresh seeds of configs/inverted_pendulum_symmetric.toml (the option was found on seeds 0-9):
#
#   fresh_runs.sh VARIANT SEED [BIN]      VARIANT h20 (the file) or h50 (the file + redm.horizon=50)
#
# trains one run (one thread; eval.episodes 5 for the per-iteration evaluation, as the runs of
# results/policy_task_starts/ section 6), then evaluates its final policy at gravities 0.5-1.5
# (10 episodes, seed 20000 + S) deployed with sac.mirror_policy (eval_*), the same weights without
# it (plain_*: a copy whose config says false) and the random policy on the same episodes
# (random_*), into ${FRESH:-/tmp/mirror_policy_fresh}/VARIANT/. Two at a time on 2 cores:
# `for s in 10 ... 19; do echo "h20 $s"; done > queue` and two workers popping lines.
set -u
V=$1; S=$2; BIN=${3:-/work/main/target/release/redm}; D=${FRESH:-/tmp/mirror_policy_fresh}/$V
mkdir -p $D
source "$(dirname "$0")/../../scripts/env.sh" >/dev/null 2>&1
cd "$(dirname "$0")/../.."
EXTRA=""; [ $V = h50 ] && EXTRA="--set redm.horizon=50"
start=$(date +%s)
$BIN train --task inverted-pendulum --seed $S --threads 1 --config configs/inverted_pendulum_symmetric.toml $EXTRA \
  --set eval.episodes=5 --set "run.runs_dir=\"$D/runs_s$S\"" --quiet > $D/train_s$S.log 2>&1
rc=$?
end=$(date +%s)
RUN=$(ls -d $D/runs_s$S/inverted-pendulum/redm*/*/ 2>/dev/null | tail -1)
P=$D/plain_s$S; mkdir -p $P/checkpoints; ln -sf $RUN/checkpoints/policy.safetensors $P/checkpoints/policy.safetensors
sed 's/^mirror_policy = true$/mirror_policy = false/' $RUN/config.toml > $P/config.toml
for G in 0.5 0.8 1.0 1.2 1.5; do
  for K in eval plain random; do
    case $K in eval) POL=$RUN ;; plain) POL=$P ;; random) POL=random ;; esac
    $BIN eval --policy $POL --task inverted-pendulum --param $G --episodes 10 --seed $((20000+S)) --threads 1 --quiet --out $D/${K}_s${S}_g$G.json > /dev/null 2>&1
  done
done
echo "$V seed $S rc $rc wall $((end-start)) run $RUN" >> $D/../done.txt
