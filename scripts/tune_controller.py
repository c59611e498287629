"""Tune the controller's task precisions by gradient descent through differentiable rollouts.

Objects are random GP-prior shapes (:class:`~torch_gpis.shapes.RandomShape`, 3-D, a few
centimetres across) placed on the table (z = 0) in the reachable region (x in [0.45, 0.65],
|y| <= 0.15). The controller sees each object only through a GP posterior conditioned on points
and normals of its surface (as in ``torch-gpis reach --potential gp``); the grasp is scored on
the true shape. Each Adam iteration runs the rollout on the training shapes (one fixed set, or a
fresh batch per iteration with ``--resample``) for a fixed budget of ``--steps`` steps from the
home posture with ``differentiable=True`` and descends the mean
:func:`~torch_gpis.control.rollout.grasp_cost` of the final postures with respect to the
log-precisions named by ``--weights``; with the fixed set, the weights of the lowest training
cost seen are kept (the closed-loop cost is rough: over tens of steps its gradient, exact as it
is, predicts the cost only over small changes of the weights, so Adam's path is not monotone).
Adaptive damping is off in both the default and the tuned controller unless
``--adaptive-damping`` is given (its threshold switch makes the cost jump). The script prints
the grasp metrics on held-out shapes (another seed) before and after tuning, at the same step
budget.

Usage: python scripts/tune_controller.py [--iterations N] [--batch B] [--steps T]
       [--held-out B] [--weights palm tip ...] [--lr LR] [--seed S] [--threads T]
       [--resample] [--adaptive-damping]
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from torch_gpis.control import ControllerConfig, ReachGraspController
from torch_gpis.control.robot import Robot
from torch_gpis.control.rollout import grasp_cost, grasp_metrics, rollout
from torch_gpis.gp.gpis import GPIS
from torch_gpis.gp.kernels import SquaredExponential
from torch_gpis.potential import Potential
from torch_gpis.shapes import RandomShape

# A prior mean of 2 (variance 1) keeps negative blobs away from the centred object rare, so
# the cube can be large enough to hold the hand of a grasp (the metrics read the true shape
# at the palm).
PRIOR = 2.0
HALF = 0.12  # half side of the cube each object is drawn in (metres; the palm stays inside)


class Placed(Potential):
    """A batched potential translated by ``offset`` `(B, 3)`: ``f(x) = base(x - offset)``."""

    def __init__(self, base: Potential, offset: torch.Tensor) -> None:
        self.base, self.offset, self.dim = base, offset, 3

    def mean_grad_hess(self, x: torch.Tensor):
        return self.base.mean_grad_hess(x - self.offset[:, None])

    def mean_and_grad(self, x: torch.Tensor):
        return self.base.mean_and_grad(x - self.offset[:, None])


def surface_points(shape: RandomShape, n: int, gen: torch.Generator):
    """``n`` points `(B, n, 3)` on each object's surface and their outward unit normals.

    Random points of the object's cube are projected onto ``f = 0`` by Newton steps along the
    gradient; the ``n`` best converged points of each object are kept.
    """
    b = shape.batch_shape[0]
    x = (2 * torch.rand(b, 8 * n, 3, generator=gen, dtype=torch.float64) - 1) * 0.04
    for _ in range(30):
        f, g = shape.mean_and_grad(x)
        x = x - (f / (g * g).sum(-1).clamp_min(1e-12))[..., None] * g
        x = x.clamp(-HALF, HALF)
    f, g = shape.mean_and_grad(x)
    order = f.abs().argsort(-1)[:, :n]
    x = x.gather(1, order[..., None].expand(-1, -1, 3))
    g = g.gather(1, order[..., None].expand(-1, -1, 3))
    return x, g / g.norm(dim=-1, keepdim=True)


def objects(batch: int, seed: int, n_points: int):
    """Random objects on the table: the true shapes, GP posteriors of them, approach points."""
    gen = torch.Generator().manual_seed(seed)
    base = RandomShape(
        batch, 3, length_scale=0.035, prior_mean=PRIOR, domain=(-HALF, HALF), generator=gen,
        dtype=torch.float64,
    )  # fmt: skip
    pts, nrm = surface_points(base, n_points, gen)
    # Stand each object on the table: its lowest surface point goes to z = 0.
    xy = torch.rand(batch, 2, generator=gen, dtype=torch.float64)
    offset = torch.stack([0.45 + 0.2 * xy[:, 0], 0.3 * xy[:, 1] - 0.15, -pts[..., 2].amin(-1)], -1)
    pts = pts + offset[:, None]
    slope = 3.0
    gp = GPIS(SquaredExponential(length_scale=0.05, variance=1.0), prior_mean=1.0)
    post = gp.condition(
        pts, normals=nrm, point_noise=1e-4, normal_noise=0.3 * slope**2, normal_scale=slope
    )
    return Placed(base, offset), post, pts.mean(-2)


def evaluate(robot, cfg, scene, steps, differentiable):
    """Mean grasp cost and the metrics of the final postures."""
    shape, post, approach = scene
    ctl = ReachGraspController(robot, cfg)
    q0 = robot.home(approach.shape[0])
    traj = rollout(
        ctl, post, q0, steps=steps, approach=approach, differentiable=differentiable,
        stop_early=False,
    )  # fmt: skip
    m = grasp_metrics(robot, shape, traj.final)
    return grasp_cost(m).mean(), m, traj


def summary(m: dict, traj, cost: torch.Tensor) -> dict[str, float]:
    return {
        "cost": float(cost),
        "|tip| mm": 1e3 * float(m["tip_distance"].abs().mean()),
        "opposition": float(m["opposition"].mean()),
        "palm align": float(m["palm_alignment"].mean()),
        "converged": float(traj.converged.double().mean()),
        "above table": float((m["min_height_above_table"] > 0).double().mean()),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--iterations", type=int, default=25)
    p.add_argument("--batch", type=int, default=8, help="training shapes per iteration")
    p.add_argument("--held-out", type=int, default=16, help="held-out shapes")
    p.add_argument("--steps", type=int, default=60, help="fixed step budget of each rollout")
    p.add_argument("--points", type=int, default=60, help="surface observations per object")
    p.add_argument(
        "--weights", nargs="+", default=["palm", "palm_axis", "tip", "align", "opposition"]
    )
    p.add_argument("--lr", type=float, default=0.05, help="Adam step on the log-weights")
    p.add_argument(
        "--resample", dest="fixed", action="store_false",
        help="draw a fresh training batch each iteration (default: one fixed training set)",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--adaptive-damping", action="store_true",
        help="keep the controller's adaptive damping (a discontinuous switch) on",
    )  # fmt: skip
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    robot = Robot()
    default = ControllerConfig()
    log_w = {
        k: torch.tensor(math.log(float(getattr(default, k))), dtype=torch.float64).requires_grad_()
        for k in args.weights
    }
    opt = torch.optim.Adam(list(log_w.values()), lr=args.lr)
    held_out = objects(args.held_out, 10_000 + args.seed, args.points)

    # Adaptive damping switches on a threshold (a step reversing the previous one), which
    # makes the final posture jump as the weights change: tune and compare without it.
    fixed = {} if args.adaptive_damping else {"damping_grow": 1.0}
    default = ControllerConfig(**fixed)

    def config() -> ControllerConfig:
        return ControllerConfig(**fixed, **{k: v.exp() for k, v in log_w.items()})

    with torch.no_grad():
        before = summary(*_metrics(robot, default, held_out, args.steps))
    t0 = time.perf_counter()
    train = objects(args.batch, args.seed, args.points)
    best = (math.inf, {})
    for it in range(args.iterations):
        scene = train if args.fixed else objects(args.batch, args.seed * 1000 + it, args.points)
        loss, _, _ = evaluate(robot, config(), scene, args.steps, differentiable=True)
        if float(loss.detach()) < best[0]:  # the weights this loss was computed with
            best = (float(loss), {k: v.detach().clone() for k, v in log_w.items()})
        opt.zero_grad()
        loss.backward()
        if not all(bool(torch.isfinite(v.grad).all()) for v in log_w.values()):
            raise RuntimeError(f"non-finite gradient at iteration {it}")
        opt.step()
        w = " ".join(f"{k}={float(v.detach().exp()):.4g}" for k, v in log_w.items())
        elapsed = time.perf_counter() - t0
        print(f"iter {it:3d}  train cost {float(loss.detach()):.4f}  {w}  ({elapsed:.0f} s)")
    if args.fixed:  # keep the weights with the lowest training cost seen
        with torch.no_grad():
            for k, v in best[1].items():
                log_w[k].copy_(v)
        print(f"lowest training cost {best[0]:.4f}")
    with torch.no_grad():
        tuned = config()
        after = summary(*_metrics(robot, tuned, held_out, args.steps))

    print(f"\nheld-out: {args.held_out} shapes (seed {10_000 + args.seed}), {args.steps} steps")
    print(f"{'metric':<14}{'default':>12}{'tuned':>12}")
    for k in before:
        print(f"{k:<14}{before[k]:>12.4f}{after[k]:>12.4f}")
    print("\ntuned weights: " + ", ".join(f"{k}={float(getattr(tuned, k)):.4g}" for k in log_w))


def _metrics(robot, cfg, scene, steps):
    # The same fixed-budget rollout the tuning differentiates (no robot frozen).
    cost, m, traj = evaluate(robot, cfg, scene, steps, differentiable=True)
    return m, traj, cost


if __name__ == "__main__":
    main()
