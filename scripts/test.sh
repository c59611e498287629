#!/usr/bin/env bash
# Set up (scripts/setup.sh), then lint, run the test suite, build the docs strictly
# (scripts/docs.sh) and smoke-test the wheel in a fresh environment (scripts/smoke_wheel.sh).
# Extra arguments go to pytest. The tests run in TEST_WORKERS processes (pytest-xdist, default
# 2: on a 2-core machine the suite takes about 80 % of one process's time; 0 runs them in this
# process). SKIP_SMOKE=1 skips the wheel smoke test.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
stage() { echo "[test] $1 done at $SECONDS s"; }
bash scripts/setup.sh
stage setup
py="${VENV:-$root/.venv}/bin/python"
"$py" -m ruff check torch_gpis tests scripts
"$py" -m ruff format --check torch_gpis tests scripts
workers="${TEST_WORKERS:-2}"
if [ "$workers" = 0 ]; then
  "$py" -m pytest -q "$@"
else
  "$py" -m pytest -q -n "$workers" "$@"
fi
stage tests
site="$(mktemp -d)"
SITE="$site" bash scripts/docs.sh
rm -rf "$site"
stage docs
if [ "${SKIP_SMOKE:-0}" != 1 ]; then
  bash scripts/smoke_wheel.sh
  stage "wheel smoke test"
fi
