"""Throughput of batched grasp evaluation; prints numbers measured in one run.

- episodes/s with B = 1, 4, 8 environments per worker on 1 worker, and B = 8 on 2 workers;
- the ratio of batched (B = 8) to unbatched (B = 1) throughput per core;
- how one B = 8 batch splits its time between PyBullet (stepping and state reads) and the
  controller (kinematics, potential, task variables, solve), by profiling it in-process.

Usage: python scripts/bench_evaluate.py [--episodes 8] [--shape-source parametric]
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import tempfile
import time

from torch_gpis.evaluation import make_specs, run_evaluation
from torch_gpis.sim.batch import run_episodes
from torch_gpis.sim.scene import REACHABLE_X, REACHABLE_Y

FN = "torch_gpis.sim.batch:run_episodes"


def specs(n: int, source: str):
    per = max(1, n // 3)
    sp = make_specs(["box", "cylinder", "ball"], per + 1, [source], 1, (REACHABLE_X, REACHABLE_Y))
    return sp[:n]


def throughput(sp, batch: int, workers: int) -> tuple[float, float]:
    with tempfile.TemporaryDirectory() as out:
        t = time.perf_counter()
        recs = run_evaluation(sp, FN, out, batch_size=batch, workers=workers, progress=False)
        dt = time.perf_counter() - t
    return len(recs) / dt, sum(r["success"] for r in recs) / len(recs)


def split(sp) -> dict[str, float]:
    prof = cProfile.Profile()
    eps = [s.to_dict() for s in sp]
    t = time.perf_counter()
    prof.enable()
    run_episodes(eps)
    prof.disable()
    total = time.perf_counter() - t
    stats = pstats.Stats(prof).stats
    pyb = sum(
        v[2]
        for (file, _, name), v in stats.items()
        if "pybullet" in file or name.startswith("<built-in method pybullet")
    )
    ctrl = sum(
        v[3]
        for (file, _, name), v in stats.items()
        if file.endswith("controller.py") and name == "step"
    )
    return {"total": total, "pybullet": pyb, "controller": ctrl}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--shape-source", default="parametric")
    args = ap.parse_args()
    sp = specs(args.episodes, args.shape_source)
    print(f"{len(sp)} episodes ({args.shape_source}), episodes/s (success rate):")
    rates = {}
    for b in (1, 4, 8):
        rates[b], ok = throughput(sp, b, 1)
        print(f"  1 worker,  B = {b}: {rates[b]:.3f} ep/s ({ok:.2f})")
    two, ok = throughput(specs(2 * args.episodes, args.shape_source), 8, 2)
    print(f"  2 workers, B = 8: {two:.3f} ep/s ({ok:.2f})")
    print(f"batched (B = 8) / unbatched (B = 1) per core: {rates[8] / rates[1]:.2f}x")
    print(f"2 workers / 1 worker at B = 8: {two / rates[8]:.2f}x")
    s = split(sp[:8])
    pyb, ctrl = 100 * s["pybullet"] / s["total"], 100 * s["controller"] / s["total"]
    print(
        f"one B = {min(8, len(sp))} batch in-process: {s['total']:.1f} s, "
        f"PyBullet {pyb:.0f} %, controller {ctrl:.0f} %"
    )


if __name__ == "__main__":
    main()
