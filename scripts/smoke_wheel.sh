#!/usr/bin/env bash
# Wheel smoke test: build the wheel, install it into a fresh virtual environment outside the
# checkout and run the robot, a short `torch-gpis reach` and one `torch-gpis grasp` there, from
# a temporary working directory, so that nothing can come from the source tree.
#
# Environment:
#   VENV        environment that builds the wheel (default: .venv in the repository root; it
#               needs setuptools, which scripts/setup.sh installs)
#   PYTHON      interpreter for the fresh environment (default: python3)
#   TORCH_SPEC  pip arguments that install torch first (default: torch==2.13.0)
#   SMOKE_EXTRAS extras installed with the wheel (default: sim,viz, what reach and grasp need)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
py="${VENV:-$root/.venv}/bin/python"
PYTHON="${PYTHON:-python3}"
TORCH_SPEC="${TORCH_SPEC:-torch==2.13.0}"
SMOKE_EXTRAS="${SMOKE_EXTRAS:-sim,viz}"
export PIP_DISABLE_PIP_VERSION_CHECK=1
unset PYTHONPATH

tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
t0=$SECONDS
echo "[smoke] building the wheel"
"$py" -m pip wheel -q --no-deps --no-build-isolation -w "$tmp/dist" "$root"
wheel="$(ls "$tmp"/dist/torch_gpis-*.whl)"
echo "[smoke] fresh environment in $tmp/venv"
"$PYTHON" -m venv "$tmp/venv"
vpy="$tmp/venv/bin/python"
# shellcheck disable=SC2086  # TORCH_SPEC is a list of pip arguments on purpose
"$vpy" -m pip install -q $TORCH_SPEC
"$vpy" -m pip install -q "$wheel[$SMOKE_EXTRAS]"
echo "[smoke] installed in $((SECONDS - t0)) s"

mkdir "$tmp/cwd"
cd "$tmp/cwd"
"$vpy" - "$root" <<'PY'
import sys
import sysconfig
from pathlib import Path

import torch_gpis
from torch_gpis.control.robot import Robot

site = Path(sysconfig.get_paths()["purelib"]).resolve()
checkout = Path(sys.argv[1]).resolve()
module = Path(torch_gpis.__file__).resolve()
urdf = Path(Robot().urdf_path).resolve()
assert module.is_relative_to(site), f"torch_gpis imported from {module}, not {site}"
assert urdf.is_file() and urdf.is_relative_to(site), f"URDF at {urdf}, not in {site}"
assert not urdf.is_relative_to(checkout)
print(f"[smoke] Robot().urdf_path = {urdf}")
PY
tg="$tmp/venv/bin/torch-gpis"
"$tg" reach --object sphere --position 0.55 0 0.04 --steps 40 --out reach
test -s reach/summary.json && test -s reach/costs.png
"$tg" grasp --object box --out grasp
test -s grasp/summary.json && test -s grasp/plot.png && ls grasp/frame_*.png > /dev/null
echo "[smoke] wheel smoke test passed in $((SECONDS - t0)) s"
