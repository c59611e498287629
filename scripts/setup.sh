#!/usr/bin/env bash
# Set up a virtual environment with torch_gpis and its extras; safe to run again (no-op when
# nothing changed).
#
# Environment:
#   VENV        where the environment goes (default: .venv in the repository root)
#   PYTHON      interpreter used to create it (default: python3)
#   TORCH_SPEC  pip arguments that install torch (default: torch==2.13.0). torch is installed
#               first, on its own, so the project's own "torch>=2.1" is already satisfied and
#               pip never pulls a different build. Examples:
#                 TORCH_SPEC="torch==2.5.1"                  another release
#                 TORCH_SPEC="torch --index-url <wheel index>" a CUDA/ROCm/CPU wheel index
#   EXTRAS      optional dependencies to install (default: all: sim,viz,mesh,eval,ray,docs,
#               test, what the tests, the docs build and the demo need)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
VENV="${VENV:-$root/.venv}"
PYTHON="${PYTHON:-python3}"
TORCH_SPEC="${TORCH_SPEC:-torch==2.13.0}"
EXTRAS="${EXTRAS:-all}"

if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating $VENV"
  "$PYTHON" -m venv "$VENV"
fi
py="$VENV/bin/python"

# re-install only when the requirements changed
stamp="$VENV/.torch_gpis-setup"
want="$(cat pyproject.toml; echo "$TORCH_SPEC|$EXTRAS")"
want_hash="$(printf '%s' "$want" | "$py" -c 'import hashlib,sys; print(hashlib.sha256(sys.stdin.buffer.read()).hexdigest())')"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want_hash" ]; then
  exit 0
fi
export PIP_DISABLE_PIP_VERSION_CHECK=1
echo "[setup] installing $TORCH_SPEC"
# shellcheck disable=SC2086  # TORCH_SPEC is a list of pip arguments on purpose
"$py" -m pip install -q $TORCH_SPEC
echo "[setup] installing torch_gpis[$EXTRAS]"
"$py" -m pip install -q -e ".[$EXTRAS]"
echo "$want_hash" > "$stamp"
