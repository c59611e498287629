"""Throughput of continuously batched grasp evaluation; prints numbers measured in one run.

- ``torch-gpis evaluate``'s runner end to end (1 worker, its start-up included): episodes/s with
  B = 1, 4, 8, 16 slots (continuous batching: a slot whose episode ends takes the next one), the
  ratio B = 8 / B = 1, and whether every episode's success is the same at every B;
- in-process, the same queue at B = 1 and B = 8 (one thread): the wall time split into PyBullet
  stepping, the other PyBullet calls (scene building, rendering, state and contact reads), the
  controller and the rest (perception, IK, pads, bookkeeping), timed by wrapping those calls
  (no profiler: its per-call cost would inflate the Python parts); and the ceiling PyBullet
  stepping puts on the ratio (B = 1 wall time / stepping time: the stepping of an episode costs
  the same at any B, only the rest can be batched away); and the non-stepping time split as
  ``N_B = W + T / B`` (from B = 1 and 8) into the part per world ``W``, which no batching
  amortises, and the part per tick and batch ``T``, with the best ratio left if ``W`` were only
  PyBullet's own non-stepping calls.

Usage: python scripts/bench_evaluate.py [--episodes 24] [--shape-source parametric] [--device cpu]
       [--batches 1 4 8 16]

``--device`` is the episodes' torch device, as ``torch-gpis evaluate --device`` (``cpu`` or
``cuda``; PyBullet stays on the CPU): checked with the command's device type and printed in the
header. On CUDA the controller's share is timed up to a device synchronisation after each call.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import types
from collections import defaultdict

import pybullet
import torch

from torch_gpis.control.controller import ReachGraspController
from torch_gpis.evaluation import make_specs, run_evaluation
from torch_gpis.experiments._args import device as device_arg
from torch_gpis.experiments.grasp import check_device
from torch_gpis.sim.batch import run_episode_records
from torch_gpis.sim.scene import REACHABLE_X, REACHABLE_Y

FN = "torch_gpis.sim.batch:run_episode_records"


def specs(n: int, source: str):
    per = max(1, n // 3)
    sp = make_specs(["box", "cylinder", "ball"], per + 1, [source], 1, (REACHABLE_X, REACHABLE_Y))
    return sp[:n]


def throughput(sp, batch: int, device: torch.device) -> tuple[float, dict[str, bool]]:
    """Episodes/s of the runner (1 worker, a fresh worker process) and each one's success."""
    with tempfile.TemporaryDirectory() as out:
        t = time.perf_counter()
        recs = run_evaluation(sp, FN, out, batch_size=batch, workers=1, progress=False,
                              device=str(device))  # fmt: skip
        dt = time.perf_counter() - t
    return len(recs) / dt, {r["episode_id"]: bool(r["success"]) for r in recs}


class Timers:
    """Wall time spent inside PyBullet's and the controller's calls (wrapped while active)."""

    def __init__(self, device: torch.device) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self._saved: list = []
        self.device = device

    def _wrap(self, owner, name: str, key: str, sync: bool = False) -> None:
        fn = getattr(owner, name)
        seconds = self.seconds
        sync = sync and self.device.type == "cuda"

        def timed(*args, **kwargs):
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                if sync:  # the call's kernels, not only their launches
                    torch.cuda.synchronize(self.device)
                seconds[key] += time.perf_counter() - t

        self._saved.append((owner, name, fn))
        setattr(owner, name, timed)

    def __enter__(self) -> Timers:
        for name in dir(pybullet):
            if isinstance(getattr(pybullet, name), types.BuiltinFunctionType):
                key = "stepping" if name == "stepSimulation" else "other PyBullet"
                self._wrap(pybullet, name, key)
        self._wrap(ReachGraspController, "step", "controller", sync=True)
        return self

    def __exit__(self, *exc) -> None:
        for owner, name, fn in reversed(self._saved):
            setattr(owner, name, fn)


def split(sp, batch: int, device: torch.device) -> dict[str, float]:
    """The episodes in-process on ``batch`` slots: seconds per part."""
    torch.set_num_threads(1)  # as on the workers
    eps = [s.to_dict() for s in sp]
    with Timers(device) as tm:
        t = time.perf_counter()
        run_episode_records(eps, slots=batch, device=str(device))
        total = time.perf_counter() - t
    parts = dict(tm.seconds)
    parts["rest"] = total - sum(parts.values())
    parts["total"] = total
    return parts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--shape-source", default="parametric")
    ap.add_argument(
        "--device",
        type=device_arg,
        default=torch.device("cpu"),
        help="torch device of the episodes (default cpu; cuda; PyBullet stays on the cpu)",
    )
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 4, 8, 16],
                    help="slots of the end-to-end runs (with 1, the reference)")  # fmt: skip
    args = ap.parse_args()
    check_device(ap, args)  # as torch-gpis evaluate
    if 1 not in args.batches:
        ap.error("argument --batches: needs 1 (the reference)")
    sp = specs(args.episodes, args.shape_source)
    print(f"device {args.device} (shape estimate, kinematics, controller; PyBullet on cpu)")
    print(f"{len(sp)} episodes ({args.shape_source}), the runner end to end on 1 worker:")
    rates, wins = {}, {}
    for b in sorted(set(args.batches)):
        rates[b], wins[b] = throughput(sp, b, args.device)
        ok = sum(wins[b].values())
        same = "same successes as B = 1" if wins[b] == wins[1] else "SUCCESSES DIFFER from B = 1"
        print(f"  B = {b:2d}: {rates[b]:.3f} ep/s, {ok}/{len(sp)} lifted ({same})")
    if 8 in rates:
        print(f"end to end B = 8 / B = 1: {rates[8] / rates[1]:.2f}x")
    parts = {b: split(sp, b, args.device) for b in (1, 8)}
    print(f"in-process, seconds per episode ({len(sp)} episodes, one thread):")
    names = ("stepping", "other PyBullet", "controller", "rest")
    for b, p in parts.items():
        cols = ", ".join(
            f"{k} {p.get(k, 0.0) / len(sp):.3f} ({100 * p.get(k, 0.0) / p['total']:.0f} %)"
            for k in names
        )
        print(f"  B = {b}: total {p['total'] / len(sp):.3f}: {cols}")
    t1, t8, s8 = parts[1]["total"], parts[8]["total"], parts[8]["stepping"]
    print(f"non-stepping share at B = 8: {100 * (1 - s8 / t8):.0f} %")
    print(
        f"in-process B = 8 / B = 1: {t1 / t8:.2f}x; ceiling with only the stepping left "
        f"(B = 1 wall / B = 8 stepping): {t1 / s8:.2f}x"
    )
    # Split the non-stepping time N_B = W + T / B: W per world (pads, looks, scene building,
    # grasp quality: no batching amortises it), T per tick and batch (controller, kinematics)
    n1, n8 = (t1 - parts[1]["stepping"]) / len(sp), (t8 - s8) / len(sp)
    per_tick = max((n1 - n8) * 8 / 7, 0.0)
    per_world = n1 - per_tick
    p_ep = s8 / len(sp)
    pb_only = parts[8].get("other PyBullet", 0.0) / len(sp)
    best = (p_ep + pb_only + per_tick) / (p_ep + pb_only + per_tick / 8)
    print(
        f"non-stepping per episode: {per_world:.3f} s per world (does not batch), "
        f"{per_tick:.3f} s per tick at B = 1 (batches); in-process B = 8 / B = 1 if only "
        f"PyBullet's own non-stepping calls ({pb_only:.3f} s) were left per world: {best:.2f}x; "
        f"1.6x needs the batched work at B = 1 to be at least 0.75 x stepping "
        f"({0.75 * p_ep:.3f} s) even with nothing left per world"
    )
    # end to end, the worker's start-up (process, imports) is paid once at every B
    e2e1 = len(sp) / rates[1]
    startup = max(e2e1 - t1, 0.0)
    print(
        f"end to end: start-up about {startup:.1f} s (B = 1 end to end minus in-process); "
        f"ceiling with only the stepping and the start-up left: {e2e1 / (s8 + startup):.2f}x"
    )


if __name__ == "__main__":
    main()
