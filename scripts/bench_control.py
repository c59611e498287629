"""Benchmark one reach-and-grasp controller step at B = 1, 64, 1024 (one run, ratios printed).

A step is: kinematics of all tracked points (FK + Jacobians), the potential's value, gradient
and Hessian at the palm, tips and collision probes, all task variables, and the batched solve.
For each batch size the script prints the per-robot time and the share of each phase, for a
parametric sphere and for a GP posterior (200 surface points with normals, 800 observations),
and the per-robot speed-up of B = 1024 over B = 1.

Usage: python scripts/bench_control.py [--device cpu|cuda] [--dtype float64|float32] [--repeats N]
       [--threads T]
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import torch

from torch_gpis.control import ReachGraspController
from torch_gpis.control.robot import Robot
from torch_gpis.gp.gpis import GPIS
from torch_gpis.gp.kernels import SquaredExponential
from torch_gpis.shapes import Sphere


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def timed(fn, device, repeats: int) -> tuple[float, object]:
    """Median wall time of ``fn`` over ``repeats`` calls (after one warm-up)."""
    out = fn()
    times = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        out = fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2], out


def problem(robot: Robot, batch: int, kind: str, dtype, device):
    g = torch.Generator().manual_seed(batch)
    xy = torch.rand(batch, 2, generator=g, dtype=torch.float64)
    centre = torch.stack([0.45 + 0.2 * xy[:, 0], -0.15 + 0.3 * xy[:, 1], 0.04 + 0 * xy[:, 0]], -1)
    centre = centre.to(dtype=dtype, device=device)
    sphere = Sphere(centre, 0.04)
    q = robot.home(batch, like=centre)
    q = q + 0.05 * (torch.rand(q.shape, generator=g, dtype=torch.float64) - 0.5).to(q)
    if kind == "sphere":
        return sphere, q, None
    pts, nrm = sphere.sample_surface(200, generator=torch.Generator(device=device).manual_seed(0))
    gp = GPIS(SquaredExponential(length_scale=0.05, variance=1.0), prior_mean=1.0)
    post = gp.condition(pts, normals=nrm, point_noise=1e-4, normal_noise=0.3 * 9.0,
                        normal_scale=3.0)  # fmt: skip
    return post, q, pts.mean(-2)


def bench(kind: str, dtype, device, repeats: int) -> None:
    robot = Robot()
    ctl = ReachGraspController(robot)
    rows = {}
    for batch in (1, 64, 1024):
        pot, q, approach = problem(robot, batch, kind, dtype, device)
        t_step, _ = timed(partial(ctl.step, pot, q, approach=approach), device, repeats)
        t_kin, kin = timed(partial(robot.forward, q), device, repeats)
        x = kin.pos[:, ctl.field_points]
        t_pot, fgh = timed(partial(pot.mean_grad_hess, x), device, repeats)
        ctx = ctl._context(q, kin, fgh, approach)
        t_tasks, evals = timed(partial(ctl.evaluate, ctx), device, repeats)
        t_solve, _ = timed(partial(ctl.solve, evals, q, None), device, repeats)
        parts = t_kin + t_pot + t_tasks + t_solve
        rows[batch] = (t_step, t_kin / parts, t_pot / parts, t_tasks / parts, t_solve / parts)
    print(f"\n{kind} potential, {dtype}, {device}, {torch.get_num_threads()} CPU threads")
    print(f"{'B':>6} {'step ms':>9} {'us/robot':>9} {'kinem.':>7} {'potent.':>8} {'tasks':>6} "
          f"{'solve':>6}")  # fmt: skip
    for batch, (t, k, p, ts, s) in rows.items():
        print(f"{batch:>6} {t * 1e3:9.2f} {t / batch * 1e6:9.1f} {k:7.0%} {p:8.0%} {ts:6.0%} "
              f"{s:6.0%}")  # fmt: skip
    ratio = rows[1][0] / (rows[1024][0] / 1024)
    print(f"per-robot time, B=1 over B=1024: {ratio:.0f}x (target >= 30x)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    args = parser.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype)
    for kind in ("sphere", "gp"):
        bench(kind, dtype, device, args.repeats)


if __name__ == "__main__":
    main()
