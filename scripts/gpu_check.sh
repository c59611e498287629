#!/usr/bin/env bash
# The GPU measurements of docs/experiments.md in one run: the CUDA-marked tests, bench_gp's
# batched-versus-loop case (B = 64 x N = 200), bench_control (B = 1 .. 16 384 robots),
# bench_local's scaling at N = 10 000 and 100 000, and short runs of bench_estimate (one mesh,
# one count; update vs condition), bench_poisson (the GP's grid fields, one fit's time) and
# short runs of bench_evaluate and bench_grasp (the episodes' torch work on the GPU, PyBullet on
# the CPU); every figure is printed with its device.
# Exits with an error when no CUDA device is visible (the CPU suite is scripts/test.sh).
# Usage: bash scripts/gpu_check.sh [--skip-tests]   (VENV: the environment, default .venv)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
py="${VENV:-$root/.venv}/bin/python"
export PYTHONPATH="$root${PYTHONPATH:+:$PYTHONPATH}"
if ! "$py" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)"; then
  echo "gpu_check: no CUDA device (torch.cuda.is_available() is False); nothing measured" >&2
  exit 1
fi
device="$("$py" -c "import torch; print(torch.cuda.get_device_name(0))")"
stage() { echo; echo "== [$device] $1 =="; }
if [ "${1:-}" != "--skip-tests" ]; then
  stage "CUDA-marked tests"
  "$py" -m pytest -q -m cuda -p no:cacheprovider
fi
stage "bench_gp: B = 64 x N = 200 batched vs a loop (target >= 8x)"
"$py" scripts/bench_gp.py --batch-only --device cuda
stage "bench_control: B = 1 .. 16384"
"$py" scripts/bench_control.py --device cuda
stage "bench_local: N = 10 000 and 100 000 (ratio <= 15)"
"$py" scripts/bench_local.py --device cuda --skip-accuracy --sizes 10000 100000
stage "bench_estimate: bunny, 100 points, 4 draws; update vs condition, 100 objects"
"$py" scripts/bench_estimate.py --device cuda --meshes bunny --counts 100 --repeats 4
"$py" scripts/bench_estimate.py --device cuda --update --repeats 100
stage "bench_poisson: the GP's grid fields (bunny, 100 points, 3 draws); one fit of 400 points"
out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT
"$py" scripts/bench_poisson.py --device cuda --tune --meshes bunny --counts 100 --repeats 3 \
  --modes normals --no-old --out "$out"
"$py" scripts/bench_poisson.py --device cuda --time-fit 400 --threads 1
stage "bench_evaluate: 6 parametric episodes at B = 1 and 4, the in-process split"
"$py" scripts/bench_evaluate.py --device cuda --episodes 6 --batches 1 4
stage "bench_grasp: box, can, ball at one position, parametric and camera+touch"
"$py" scripts/bench_grasp.py --device cuda --positions 1 --batch 3 --out "$out/bench_grasp"
stage "done"
