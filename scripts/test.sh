#!/usr/bin/env bash
# Set up (scripts/setup.sh), then lint, run the test suite, build the docs strictly
# (scripts/docs.sh) and smoke-test the wheel in a fresh environment (scripts/smoke_wheel.sh).
# Extra arguments go to pytest. SKIP_SMOKE=1 skips the wheel smoke test.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
stage() { echo "[test] $1 done at $SECONDS s"; }
bash scripts/setup.sh
stage setup
py="${VENV:-$root/.venv}/bin/python"
"$py" -m ruff check torch_gpis tests scripts
"$py" -m ruff format --check torch_gpis tests scripts
"$py" -m pytest -q "$@"
stage tests
site="$(mktemp -d)"
SITE="$site" bash scripts/docs.sh
rm -rf "$site"
stage docs
if [ "${SKIP_SMOKE:-0}" != 1 ]; then
  bash scripts/smoke_wheel.sh
  stage "wheel smoke test"
fi
