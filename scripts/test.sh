#!/usr/bin/env bash
# The test command: set-up (cached venv + release build), then every unit and integration test,
# including those that drive real gymnasium environments through the bridge.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
source scripts/env.sh
# Unit tests never call `run::setup_torch`, so LibTorch would take one OpenMP thread per core;
# those spin-wait whenever another process holds a core (session 44: lib tests 1325 s beside a
# training run against 28 s alone). One intra-op thread; `redm` itself still sets `--threads`.
export OMP_NUM_THREADS=1
# One test thread: tch has one global RNG, and seeded learning tests must not share it.
cargo test --release "$@" -- --test-threads=1
