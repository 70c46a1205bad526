#!/bin/bash
# Pops seeds from $QUEUE (one per line, under flock) and runs `$JOB SEED` for each.
#   QUEUE=/tmp/q JOB=results/mirror_states/acrobot_runs.sh worker.sh BIN
set -u
while true; do
  s=$(flock $QUEUE.lock bash -c "l=\$(head -1 $QUEUE); [ -n \"\$l\" ] && sed -i 1d $QUEUE; echo \"\$l\"")
  [ -z "$s" ] && break
  $JOB $s "$@"
done
