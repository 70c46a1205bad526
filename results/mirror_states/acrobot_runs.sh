#!/bin/bash
# configs/acrobot_field.toml with redm.mirror_states (session 58), as session 54's runs of the file
# (results/policy_task_starts/ section 4, /tmp/s54/acro/job.sh there):
#
#   [MIRROR_STATES=false] acrobot_runs.sh SEED [BIN]
#
# (false: the file as it is, for a rerun of the baseline on another machine; session 62 ran on a
# Zen-3 machine, not session 54's Zen-5 one.)
# trains one run (one thread; eval.episodes 5 for the per-iteration evaluation), then evaluates
# its final policy at dt 0.15-0.4 (10 episodes, seed 20000 + S) into
# ${ACRO:-/tmp/mirror_states_acrobot}/. Two at a time on 2 cores: a queue of seeds and two workers
# (`worker.sh`). The symmetric deployment of the same runs: ../mirror_policy/eval_mirrored.sh.
set -u
S=$1; BIN=${2:-/work/main/target/release/redm}; D=${ACRO:-/tmp/mirror_states_acrobot}
mkdir -p $D
source "$(dirname "$0")/../../scripts/env.sh" >/dev/null 2>&1
cd "$(dirname "$0")/../.."
start=$(date +%s)
$BIN train --task acrobot --seed $S --threads 1 --config configs/acrobot_field.toml --set redm.mirror_states=${MIRROR_STATES:-true} \
  --set eval.episodes=5 --set "run.runs_dir=\"$D/runs_s$S\"" --quiet > $D/train_s$S.log 2>&1
rc=$?
end=$(date +%s)
RUN=$(ls -d $D/runs_s$S/acrobot/redm*/*/ 2>/dev/null | tail -1)
echo "seed $S rc $rc wall $((end-start)) run $RUN" >> $D/done.txt
for DT in 0.15 0.2 0.25 0.3 0.4; do
  $BIN eval --policy $RUN --task acrobot --param $DT --episodes 10 --seed $((20000+S)) --threads 1 --quiet --out $D/eval_s${S}_dt$DT.json > $D/eval_s${S}_dt$DT.log 2>&1
done
