#!/usr/bin/env bash
# One-time (cached) set-up for redm on a fresh machine:
#   1. a Python venv with torch/gymnasium/mujoco/..., cached OUTSIDE the clone under
#      $REDM_CACHE (default ~/.cache/redm), keyed by the hash of requirements.txt;
#   2. `.venv` in the repo as a symlink to it;
#   3. `cargo build --release` with the environment that tch/pyo3 need, fixed here in one place.
# Re-running is cheap: an existing venv with a completion marker is reused.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
# shellcheck source=scripts/env.sh
source "$root/scripts/env.sh"

if [ ! -f "$REDM_VENV/.redm-complete" ]; then
  echo "[setup] creating Python venv $REDM_VENV (requirements hash $REDM_REQ_HASH)" >&2
  base_python="${REDM_BASE_PYTHON:-$(command -v python3)}"
  # pyenv shims resolve to the real interpreter; the venv must point at a Python with a shared libpython.
  base_python="$("$base_python" -c 'import sys; print(sys.executable)')"
  # Built in place; the marker written last tells a finished venv from an interrupted one.
  rm -rf "$REDM_VENV"
  mkdir -p "$(dirname "$REDM_VENV")"
  "$base_python" -m venv "$REDM_VENV"
  "$REDM_VENV/bin/python" -m pip install --quiet --upgrade pip
  "$REDM_VENV/bin/python" -m pip install --quiet -r requirements.txt
  touch "$REDM_VENV/.redm-complete"
else
  echo "[setup] reusing Python venv $REDM_VENV" >&2
fi
ln -sfn "$REDM_VENV" "$root/.venv"

if [ "${REDM_SKIP_BUILD:-0}" != 1 ]; then
  echo "[setup] cargo build --release" >&2
  if ! command -v cargo >/dev/null 2>&1; then
    echo "[setup] error: cargo not found on PATH or in ~/.cargo/bin; install Rust (https://rustup.rs) first" >&2
    exit 1
  fi
  cargo build --release --quiet
fi
