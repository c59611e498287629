#!/usr/bin/env bash
# Set up (scripts/setup.sh) and run the test suite and the linter. Extra arguments go to pytest.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
py="${VENV:-$root/.venv}/bin/python"
"$py" -m ruff check torch_gpis tests scripts
"$py" -m ruff format --check torch_gpis tests scripts
"$py" -m pytest -q "$@"
