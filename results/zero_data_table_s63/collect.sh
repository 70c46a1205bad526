#!/usr/bin/env bash
# Copies what results/zero_data_table_s63/README.md reads from a finished `redm experiment
# zero-data` directory: its summary and CSV table, the figures, and each run's config and
# per-iteration metrics.  Usage: collect.sh EXPERIMENT_DIR
set -euo pipefail
exp="$1"
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cp "$exp/summary.md" "$exp/zero_data.csv" "$here/"
mkdir -p "$here/plots" "$here/iterations"
cp "$exp"/plots/*.png "$here/plots/"
for run in "$exp"/*/seed_*; do
    task="$(basename "$(dirname "$run")")"
    seed="$(basename "$run")"
    cp "$run/iteration.csv" "$here/iterations/${task}_${seed}.csv"
    cp "$run/config.toml" "$here/iterations/${task}_${seed}.config.toml"
done
for expert in "$exp"/*/expert_*; do
    [ -f "$expert/report.json" ] && cp "$expert/report.json" "$here/iterations/$(basename "$(dirname "$expert")")_$(basename "$expert").report.json"
done
echo "copied from $exp"
