"""Throughput of batched grasp evaluation; prints numbers measured in one run.

- episodes/s with B = 1, 4, 8 environments per worker on 1 worker, and B = 8 on 2 workers;
- the ratio of batched (B = 8) to unbatched (B = 1) throughput per core;
- how the same episodes split their time between PyBullet (stepping and state reads), the
  controller (kinematics, potential, task variables, solve) and the rest, in-process at B = 1
  and B = 8 (profiled, one thread), and the ceiling that PyBullet alone puts on the ratio.

Usage: python scripts/bench_evaluate.py [--episodes 16] [--shape-source parametric]
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import tempfile
import time

from torch_gpis.evaluation import make_specs, run_evaluation
from torch_gpis.sim.batch import run_episode_records
from torch_gpis.sim.scene import REACHABLE_X, REACHABLE_Y

FN = "torch_gpis.sim.batch:run_episode_records"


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


def split(sp, batch: int) -> dict[str, float]:
    """Profile the episodes in-process in batches of ``batch``: seconds per part."""
    import torch

    torch.set_num_threads(1)  # as on the workers
    prof = cProfile.Profile()
    eps = [s.to_dict() for s in sp]
    t = time.perf_counter()
    prof.enable()
    for i in range(0, len(eps), batch):
        run_episode_records(eps[i : i + batch])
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
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--shape-source", default="parametric")
    args = ap.parse_args()
    sp = specs(args.episodes, args.shape_source)
    print(f"{len(sp)} episodes ({args.shape_source}) through the runner, episodes/s (success):")
    rates = {}
    for b in (1, 4, 8):
        rates[b], ok = throughput(sp, b, 1)
        print(f"  1 worker,  B = {b}: {rates[b]:.3f} ep/s ({ok:.2f})")
    two, ok = throughput(specs(2 * args.episodes, args.shape_source), 8, 2)
    print(f"  2 workers, B = 8: {two:.3f} ep/s ({ok:.2f}, {2 * args.episodes} episodes)")
    print(f"batched (B = 8) / unbatched (B = 1) per core: {rates[8] / rates[1]:.2f}x")
    print(f"2 workers / 1 worker at B = 8: {two / rates[8]:.2f}x")
    n = min(8, len(sp))
    parts = {b: split(sp[:n], b) for b in (1, 8)}
    print(f"the first {n} episodes in-process, seconds per episode:")
    for b, s in parts.items():
        other = s["total"] - s["pybullet"] - s["controller"]
        print(
            f"  B = {b}: total {s['total'] / n:.3f}, PyBullet {s['pybullet'] / n:.3f} "
            f"({100 * s['pybullet'] / s['total']:.0f} %), controller {s['controller'] / n:.3f} "
            f"({100 * s['controller'] / s['total']:.0f} %), other {other / n:.3f}"
        )
    t1, t8, p8 = parts[1]["total"], parts[8]["total"], parts[8]["pybullet"]
    print(
        f"in-process B = 8 / B = 1: {t1 / t8:.2f}x; ceiling with only PyBullet left: {t1 / p8:.2f}x"
    )


if __name__ == "__main__":
    main()
