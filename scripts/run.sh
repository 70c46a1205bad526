#!/usr/bin/env bash
# The main job on the embedded default configuration: set-up, then `redm train`.
# Extra arguments go to `redm train` (e.g. --config configs/acrobot.toml --seed 1).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
exec "$root/target/release/redm" train "$@"
