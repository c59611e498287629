"""Kinematic rollout of the reach-and-grasp controller (no physics).

:func:`rollout` applies :meth:`ReachGraspController.step` to ``B`` robots until each one's
fingertips rest on the surface or a step limit is reached, and returns the whole trajectory as
tensors. A robot that has converged is frozen (its joints no longer change), so a batched run
equals the same robots run one at a time.

With ``differentiable=True`` the rollout runs exactly ``steps`` steps and keeps the autograd
graph: no robot is frozen and nothing is detached, so a final grasp metric
(:func:`grasp_metrics`, :func:`grasp_cost`) can be differentiated with respect to whatever the
potential was built from (GP observations, hyperparameters) and to the controller's weights
(:class:`~torch_gpis.control.controller.ControllerConfig` precisions given as tensors).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from torch_gpis.control.controller import TABLE_POINTS, ReachGraspController
from torch_gpis.control.robot import TIPS, Robot
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.potential import Potential


@dataclass
class Trajectory:
    """A batched controller rollout of ``T`` steps.

    Attributes:
        q: Joints `(T + 1, B, Q)`, start included.
        dq: Joint steps `(T, B, Q)` (zero after a robot converged).
        errors: Task name -> ``|y* - y|`` `(T, B)` at each step.
        costs: Task name -> weighted cost `(T, B)` at each step.
        tip_distance: Fingertip distance estimates ``f / sigma`` `(T, B, 3)` (metres).
        converged: `(B,)` bool, whether the fingertips came to rest on the surface.
        steps: `(B,)` long, steps taken until convergence (``T`` where not converged).
    """

    q: torch.Tensor
    dq: torch.Tensor
    errors: dict[str, torch.Tensor]
    costs: dict[str, torch.Tensor]
    tip_distance: torch.Tensor
    converged: torch.Tensor
    steps: torch.Tensor

    @property
    def final(self) -> torch.Tensor:
        """The last configuration `(B, Q)`."""
        return self.q[-1]


def rollout(
    controller: ReachGraspController,
    potential: Potential,
    q0: torch.Tensor,
    *,
    steps: int = 300,
    approach: torch.Tensor | None = None,
    tip_tolerance: float = 1e-3,
    settle: int = 10,
    stop_early: bool = True,
    differentiable: bool = False,
    sites: torch.Tensor | None = None,
    site_scale: torch.Tensor | None = None,
    tip_scale: torch.Tensor | None = None,
) -> Trajectory:
    """Run the controller from ``q0`` until the fingertips rest on the surface.

    A robot converges once every fingertip's distance estimate ``|f / sigma|`` has stayed
    below ``tip_tolerance`` for ``settle`` consecutive steps; from then on it is frozen. (A
    joint-speed criterion would be stricter than the task asks: on a GP's slightly bumpy
    surface the fingers keep sliding by fractions of a millimetre while touching it.)

    Args:
        controller: The controller (its robot defines ``Q``).
        potential: The object potential, batch shape `(B,)` or `()`.
        q0: Start joints `(B, Q)`.
        steps: Step limit ``T``.
        approach: Optional approach points `(B, 3)` (see the controller).
        tip_tolerance: Fingertip distance tolerance (metres, in the potential's distance
            estimate).
        settle: Consecutive steps the fingertips must stay within the tolerance.
        stop_early: Stop when every robot has converged (the trajectory is then shorter).
        differentiable: Run exactly ``steps`` steps without freezing converged robots, so that
            the trajectory is a smooth function of its inputs (``converged`` and ``steps`` are
            still reported). Gradients flow through every step; memory grows with ``steps``.
        sites: Optional fingertip sites `(B, 3, 3)` (see :meth:`ReachGraspController.step`),
            fixed over the rollout.
        site_scale: Their per-robot scales `(B,)` (with ``sites``).
        tip_scale: Optional per-tip precision factors `(B, 3)` of the tip-potential and
            alignment variables (see :meth:`ReachGraspController.step`), fixed over the rollout.

    Returns:
        A :class:`Trajectory`.
    """
    if not isinstance(steps, int) or steps < 1:
        raise InputDataError(f"`steps` must be a positive int, got {steps!r}")
    if not isinstance(settle, int) or settle < 1:
        raise InputDataError(f"`settle` must be a positive int, got {settle!r}")
    if q0.dim() != 2:
        raise ShapeError(f"`q0` must have shape (B, Q), got {tuple(q0.shape)}")
    q = q0.clone()
    velocity = torch.zeros_like(q)
    scale = None
    done = torch.zeros(q.shape[0], dtype=torch.bool, device=q.device)
    on_surface = torch.zeros(q.shape[0], dtype=torch.long, device=q.device)
    n_steps = torch.full((q.shape[0],), steps, dtype=torch.long, device=q.device)
    qs, dqs, tips = [q], [], []
    errors: dict[str, list[torch.Tensor]] = {}
    costs: dict[str, list[torch.Tensor]] = {}
    for t in range(steps):
        res = controller.step(potential, q, velocity, approach=approach, damping_scale=scale,
                              sites=sites, site_scale=site_scale,
                              tip_scale=tip_scale)  # fmt: skip
        # Freezing a converged robot makes the trajectory jump where convergence happens, so the
        # differentiable rollout does not freeze.
        dq = res.dq if differentiable else torch.where(done[:, None], 0.0, res.dq)
        q = q + dq
        velocity = dq
        scale = res.damping_scale
        for name in res.errors:
            errors.setdefault(name, []).append(res.errors[name])
            costs.setdefault(name, []).append(res.costs[name])
        tips.append(res.tip_distance)
        qs.append(q)
        dqs.append(dq)
        touching = res.tip_distance.abs().amax(-1) < tip_tolerance
        on_surface = torch.where(touching, on_surface + 1, torch.zeros_like(on_surface))
        resting = on_surface >= settle
        newly = resting & ~done
        n_steps = torch.where(newly, torch.full_like(n_steps, t + 1), n_steps)
        done = done | resting
        if stop_early and not differentiable and bool(done.all()):
            break
    return Trajectory(
        q=torch.stack(qs),
        dq=torch.stack(dqs),
        errors={k: torch.stack(v) for k, v in errors.items()},
        costs={k: torch.stack(v) for k, v in costs.items()},
        tip_distance=torch.stack(tips),
        converged=done,
        steps=n_steps,
    )


def grasp_metrics(
    robot: Robot, shape: Potential, q: torch.Tensor, table_height: float = 0.0
) -> dict[str, torch.Tensor]:
    """Geometric quality of final postures against the true object.

    Every metric except ``joint_limit_violations`` is differentiable with respect to ``q`` and
    to the shape's parameters (see :func:`grasp_cost`).

    Args:
        robot: The :class:`~torch_gpis.control.robot.Robot`.
        shape: The true object, batch shape `(B,)` or `()`: a potential; where it offers
            ``signed_distance(x)`` (the parametric shapes of :mod:`torch_gpis.shapes`) the
            fingertip distances are exact, otherwise (e.g. a
            :class:`~torch_gpis.shapes.RandomShape`) they are the first-order estimate
            ``f / |grad f|``.
        q: Joints `(B, Q)`.
        table_height: Table top height (metres).

    Returns:
        ``tip_distance`` `(B, 3)` (signed distances of the fingertips, metres),
        ``opposition`` `(B,)` (``|sum of tip normals|``), ``palm_alignment`` `(B,)`
        (``-<palm normal, unit outward surface normal at the palm>``, 1 = facing the object),
        ``joint_limit_violations`` `(B,)` (joints outside their limits),
        ``min_height_above_table`` `(B,)` (lowest hand probe sphere above the table, metres).
    """
    kin = robot.forward(q, jacobian=False)
    tips = robot.index(*TIPS)
    palm = robot.index("palm")
    if hasattr(shape, "signed_distance"):
        tip_distance = shape.signed_distance(kin.pos[:, tips])
    else:
        f, g = shape.mean_and_grad(kin.pos[:, tips])
        tip_distance = f / g.norm(dim=-1).clamp_min(1e-12)
    opposition = kin.z[:, tips].sum(1).norm(dim=-1)
    _, g = shape.mean_and_grad(kin.pos[:, palm])
    normal = g[:, 0] / g[:, 0].norm(dim=-1, keepdim=True).clamp_min(1e-12)
    palm_alignment = -(kin.z[:, palm[0]] * normal).sum(-1)
    lo, hi = robot.limits(q)
    violations = ((q < lo - 1e-9) | (q > hi + 1e-9)).sum(-1)
    probes = robot.index(*TABLE_POINTS)
    height = kin.pos[:, probes, 2] - robot.radii(q)[probes] - table_height
    return {
        "tip_distance": tip_distance,
        "opposition": opposition,
        "palm_alignment": palm_alignment,
        "joint_limit_violations": violations,
        "min_height_above_table": height.amin(-1),
    }


def grasp_cost(metrics: dict[str, torch.Tensor], distance_scale: float = 0.01) -> torch.Tensor:
    """A scalar grasp quality per robot (lower is better) from :func:`grasp_metrics`.

    ``mean_tips |tip_distance| / distance_scale + opposition + (1 - palm_alignment)``: a
    centimetre of fingertip gap weighs as much as a unit of opposition or palm misalignment
    (each 0 for an ideal grasp). Differentiable wherever no fingertip is exactly on the surface.

    Args:
        metrics: The output of :func:`grasp_metrics` for `B` robots.
        distance_scale: Fingertip distance counted as one unit (metres).

    Returns:
        The cost `(B,)`.
    """
    if not distance_scale > 0:
        raise InputDataError(f"`distance_scale` must be > 0, got {distance_scale!r}")
    tips = metrics["tip_distance"].abs().mean(-1) / distance_scale
    return tips + metrics["opposition"] + (1.0 - metrics["palm_alignment"])
