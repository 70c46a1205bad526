#!/usr/bin/env bash
# The test command: set-up (cached venv + release build), then every unit and integration test,
# including those that drive real gymnasium environments through the bridge.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
source scripts/env.sh
# One test thread: tch has one global RNG, and seeded learning tests must not share it.
cargo test --release "$@" -- --test-threads=1
