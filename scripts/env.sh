# Sourced by the scripts: the one place that fixes the build environment of tch and pyo3.
# Changing any of these between builds rebuilds torch-sys's C++ part (~2 min), so keep them here.
_redm_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
REDM_REQ_HASH="$(sha256sum "$_redm_root/requirements.txt" | cut -c1-16)"
REDM_CACHE="${REDM_CACHE:-$HOME/.cache/redm}"
REDM_VENV="${REDM_VENV:-$REDM_CACHE/venv-$REDM_REQ_HASH}"
export REDM_REQ_HASH REDM_CACHE REDM_VENV
# torch-sys only checks that LIBTORCH_USE_PYTORCH is set, but reruns its build script when the value
# changes: naming the venv here relinks against the new torch whenever the venv changes.
export LIBTORCH_USE_PYTORCH="$REDM_VENV"
export PYO3_PYTHON="$REDM_VENV/bin/python"
# rustup's default install dir, for shells that did not source ~/.profile (e.g. `env -i`).
if ! command -v cargo >/dev/null 2>&1 && [ -x "$HOME/.cargo/bin/cargo" ]; then PATH="$HOME/.cargo/bin:$PATH"; fi
export PATH="$REDM_VENV/bin:$PATH"
