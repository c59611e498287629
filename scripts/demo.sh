#!/usr/bin/env bash
# Set up (scripts/setup.sh) and run the headless main demo; results and pictures go to $OUT
# (default: results/demo). Extra arguments go to the demo command.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
OUT="${OUT:-results/demo}"
"${VENV:-$root/.venv}/bin/torch-gpis" demo --out "$OUT" "$@"
