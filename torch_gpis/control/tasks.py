"""Task variables of the reach-and-grasp controller (paper Sec. III-C, Algorithm 1).

Every task variable maps the step context (configuration, kinematics, potential values) to a
:class:`TaskEval`: its value ``y`` `(B, D)`, target ``y*`` `(B, D)`, precision ``rho`` `(B, D)`
and Jacobian ``J = dy/dq`` `(B, D, Q)`. The step then minimises
``sum rho |y* - y - J dq|^2`` plus the control cost (see :mod:`torch_gpis.control.controller`).
Targets and precisions are treated as constants of the step (as in the paper); only ``y`` is
linearised.

Scale decisions (the paper leaves them open; they make one set of weights work for a GP
posterior with unit normals, whose slope on the surface is about 1, and for a parametric
potential ``1 - exp(-s/decay)``, whose slope is ``1/decay``, e.g. 10):

* The surface direction is the *soft-normalised* gradient ``n(x) = grad f / sigma`` with
  ``sigma = sqrt(|grad f|^2 + g0^2)`` (``g0`` = ``grad_floor``): a unit vector wherever the
  potential carries information and zero where it is flat (a GP far from its data). Alignment
  variables use ``n`` instead of the raw gradient, so their target -1 is reachable whatever the
  slope.
* Distances to the surface are the first-order estimate ``f / sigma`` (metres; the paper's ``f``
  when the slope is 1). Fingertip and collision variables use it.
* The palm attractor moves the palm target by ``palm_step`` metres along ``-v``, where ``v`` is
  ``n`` blended, where the potential is back at its far-field value, with the unit direction
  from an optional *approach point* (e.g. the centroid of the observed points) to the palm (see
  :func:`palm_direction`). The paper's ``y_h - grad f`` would ask for a 10 m step on a
  parametric shape and for none (or a random one) far from a GP's data.
* Finger opposition is the vector ``c = sum_tips z_tip`` with target 0; its cost ``rho |c|^2``
  equals the paper's ``rho |y_o|^2`` with ``y_o = |c|`` but stays smooth at ``c = 0``.
* Grasp sites (optional, :class:`TipSite`): each fingertip is attracted to a site point the
  caller chose from the estimate (:mod:`torch_gpis.control.grasp_site`), with the tip
  potential's factor ``1 - f(tip)`` times a per-robot scale; without sites its precision is 0.
* Uncertainty (optional, ``tip_scale``): a per-robot, per-tip factor `(B, 3)` (>= 0) multiplies
  the precisions of a tip's two surface variables, :class:`TipPotential` and
  :class:`TipAlignment` (Algorithm 1 gives both the same factor ``1 - f(tip)``; the surface's
  normal is as unsure as its position where the posterior is), so that a tip is attracted
  only where the estimate is confident (the idea of Dragiev, Toussaint and Gienger's 2013
  follow-up, uncertainty-aware grasping; the factor's form is the caller's). The episodes
  derive it from the posterior variance at the tips (docs/episodes.md); without it the factor
  is absent (not 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from torch_gpis.control.robot import Kinematics


@dataclass
class TaskEval:
    """One task variable evaluated for a batch.

    Attributes:
        value: ``y`` `(B, D)`.
        target: ``y*`` `(B, D)`.
        precision: ``rho`` `(B, D)` (>= 0).
        jac: ``dy/dq`` `(B, D, Q)`.
    """

    value: torch.Tensor
    target: torch.Tensor
    precision: torch.Tensor
    jac: torch.Tensor

    def error(self) -> torch.Tensor:
        """``|y* - y|`` per robot, `(B,)`."""
        return (self.target - self.value).norm(dim=-1)

    def cost(self) -> torch.Tensor:
        """``sum rho (y* - y)^2`` per robot, `(B,)`."""
        return (self.precision * (self.target - self.value) ** 2).sum(-1)


@dataclass
class Field:
    """The potential and derived quantities at ``M`` points per robot.

    Attributes:
        f: Values `(B, M)`.
        g: Gradients `(B, M, 3)`.
        h: Hessians `(B, M, 3, 3)`.
        n: Soft-normalised gradients ``g / sigma`` `(B, M, 3)`.
        dn: Their derivatives ``dn/dx`` `(B, M, 3, 3)` (row i = d n_i / dx).
        dist: Distance estimates ``f / sigma`` `(B, M)`.
        ddist: Their gradients `(B, M, 3)`.
    """

    f: torch.Tensor
    g: torch.Tensor
    h: torch.Tensor
    n: torch.Tensor
    dn: torch.Tensor
    dist: torch.Tensor
    ddist: torch.Tensor

    @classmethod
    def from_potential(cls, f, g, h, grad_floor: float) -> Field:
        """Derive directions and distances from ``f`` `(B, M)`, ``g`` `(B, M, 3)`, ``h``."""
        sigma = torch.sqrt((g * g).sum(-1) + grad_floor**2)  # (B, M)
        hg = (h @ g.unsqueeze(-1)).squeeze(-1)  # H g, (B, M, 3)
        s1 = sigma[..., None]
        n = g / s1
        # d(g/sigma)/dx = H / sigma - g (H g)^T / sigma^3  (d sigma/dx = H g / sigma)
        dn = h / s1[..., None] - g.unsqueeze(-1) * hg.unsqueeze(-2) / (s1[..., None] ** 3)
        dist = f / sigma
        ddist = g / s1 - (f[..., None] * hg) / s1**3
        return cls(f, g, h, n, dn, dist, ddist)

    def take(self, idx: list[int]) -> Field:
        """The same quantities at a subset of the ``M`` points."""
        return Field(*(t[:, idx] for t in (self.f, self.g, self.h, self.n, self.dn,
                                           self.dist, self.ddist)))  # fmt: skip


@dataclass
class StepContext:
    """Everything a task variable may read at one step.

    Attributes:
        q: Joints `(B, Q)`.
        kin: Kinematics of the robot's tracked points.
        field: :class:`Field` at :attr:`field_points` (indices into the tracked points).
        field_index: Tracked-point index -> column of :attr:`field`.
        lower: Joint lower limits `(Q,)`; ``upper`` likewise.
        approach: Optional approach points `(B, 3)` (or None).
        table_height: Height of the table plane (metres).
        config: The controller configuration (weights, margins).
        sites: Optional fingertip site points `(B, 3, 3)` (tips in ``robot_tips`` order).
        site_scale: Their per-robot precision scales `(B,)` (with ``sites``).
        tip_scale: Optional per-tip factors `(B, 3)` of the tip-potential and tip-alignment
            precisions (tips in ``robot_tips`` order), or None.
    """

    q: torch.Tensor
    kin: Kinematics
    field: Field
    field_index: dict[int, int]
    lower: torch.Tensor
    upper: torch.Tensor
    approach: torch.Tensor | None
    table_height: float
    config: object
    sites: torch.Tensor | None = None
    site_scale: torch.Tensor | None = None
    tip_scale: torch.Tensor | None = None

    def at(self, *points: int) -> Field:
        """Field at tracked points (by tracked-point index)."""
        return self.field.take([self.field_index[p] for p in points])


def soft_hinge(gap: torch.Tensor, width: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Smooth ``min(gap, 0)``: ``-width * softplus(-gap / width)`` and its derivative.

    A hard hinge is blind until the constraint is crossed, so a long step penetrates and the
    next step bounces back (chattering); the smooth one starts pushing ``~3 width`` before
    contact. ``width = 0`` gives the hard hinge.
    """
    if width <= 0:
        return gap.clamp(max=0.0), (gap < 0).to(gap.dtype)
    return -width * torch.nn.functional.softplus(-gap / width), torch.sigmoid(-gap / width)


def _row(v: torch.Tensor, jac: torch.Tensor) -> torch.Tensor:
    """``v^T J`` for ``v`` `(B, 3)` and ``J`` `(B, 3, Q)` -> `(B, 1, Q)`."""
    return (v.unsqueeze(-1) * jac).sum(-2, keepdim=True)


def palm_direction(ctx: StepContext, palm: int) -> tuple[torch.Tensor, torch.Tensor, Field]:
    """Surface direction ``v`` `(B, 3)` at the palm and its derivative ``dv/dx`` `(B, 3, 3)`.

    Without approach points ``v = n`` (the soft-normalised gradient). With them,
    ``v = (1 - lam) n + lam r_hat``, where ``r_hat`` is the unit vector from the approach point
    to the palm and ``lam = smoothstep((f - f_lo) / (f_hi - f_lo))`` rises from 0 to 1 as
    ``f`` approaches its far-field value: where a GP has returned to its bias its gradient is
    the sum of kernel tails and says nothing about where the object is.
    """
    fp = ctx.at(palm)
    n, dn = fp.n[:, 0], fp.dn[:, 0]
    if ctx.approach is None:
        return n, dn, fp
    cfg = ctx.config
    lo, hi = cfg.far_field
    d = ctx.kin.pos[:, palm] - ctx.approach
    rho = d.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    r = d / rho
    t = ((fp.f[:, :1] - lo) / (hi - lo)).clamp(0.0, 1.0)
    lam = t * t * (3.0 - 2.0 * t)
    dlam = (6.0 * t * (1.0 - t) / (hi - lo)) * fp.g[:, 0]  # (B, 3)
    eye = torch.eye(3, dtype=n.dtype, device=n.device)
    dr = (eye - r.unsqueeze(-1) * r.unsqueeze(-2)) / rho.unsqueeze(-1)
    v = (1.0 - lam) * n + lam * r
    dv = (1.0 - lam).unsqueeze(-1) * dn + lam.unsqueeze(-1) * dr
    dv = dv + (r - n).unsqueeze(-1) * dlam.unsqueeze(-2)
    return v, dv, fp


class TaskVariable:
    """Base class: a named task variable with a weight (its precision scale)."""

    name: str = "task"

    def __init__(self, weight: float) -> None:
        self.weight = float(weight)

    def evaluate(self, ctx: StepContext, robot) -> TaskEval:
        """Evaluate for the batch in ``ctx``; ``robot`` supplies point indices."""
        raise NotImplementedError


class PalmPosition(TaskVariable):
    """``y_h`` = palm position, target ``y_h - palm_step * v``, precision ``w f(y_h)``."""

    name = "palm_position"

    def __init__(self, weight: float, step: float) -> None:
        super().__init__(weight)
        self.step = float(step)

    def evaluate(self, ctx, robot):
        """Value, target, precision and Jacobian for the batch (see the class docstring)."""
        i = robot.index("palm")[0]
        v, _, fp = palm_direction(ctx, i)
        y = ctx.kin.pos[:, i]
        rho = (self.weight * fp.f[:, 0].clamp(0.0, 1.0))[:, None].expand_as(y)
        return TaskEval(y, y - self.step * v, rho, ctx.kin.jac_pos[:, i])


class PalmAxis(TaskVariable):
    """``y_p = <z_palm, v(y_h)>``, target -1, precision ``w f(y_h)``."""

    name = "palm_axis"

    def evaluate(self, ctx, robot):
        """Value, target, precision and Jacobian for the batch (see the class docstring)."""
        i = robot.index("palm")[0]
        v, dv, fp = palm_direction(ctx, i)
        z = ctx.kin.z[:, i]
        y = (z * v).sum(-1, keepdim=True)
        # dy/dq = v^T dz/dq + z^T (dv/dx) dx/dq
        jac = _row(v, ctx.kin.jac_z[:, i]) + _row((dv.transpose(-1, -2) @ z.unsqueeze(-1))[..., 0],
                                                  ctx.kin.jac_pos[:, i])  # fmt: skip
        rho = (self.weight * fp.f[:, 0].clamp(0.0, 1.0))[:, None]
        return TaskEval(y, torch.full_like(y, -1.0), rho, jac)


def _tip_weight(w: float, f: torch.Tensor, scale: torch.Tensor | None = None) -> torch.Tensor:
    # Algorithm 1: rho proportional to 1 - f(tip); clipped at 0 where a GP overshoots above 1.
    # The optional per-tip scale (B, 3) multiplies the factor before the weight, as the fused
    # path does (its factors meet the weights in one product).
    fac = (1.0 - f).clamp_min(0.0)
    return w * (fac if scale is None else fac * scale)


class TipPotential(TaskVariable):
    """``y_s = f(tip) / sigma`` per fingertip (metres), target 0, precision ``w (1 - f(tip))``.

    With ``ctx.tip_scale`` `(B, 3)` the precision is ``w (1 - f(tip)) s_tip``.
    """

    name = "tip_potential"

    def evaluate(self, ctx, robot):
        """Value, target, precision and Jacobian for the batch (see the class docstring)."""
        idx = robot.index(*robot_tips(robot))
        ft = ctx.at(*idx)
        jac = (ft.ddist.unsqueeze(-1) * ctx.kin.jac_pos[:, idx]).sum(-2)  # (B, 3, Q)
        rho = _tip_weight(self.weight, ft.f, ctx.tip_scale)
        return TaskEval(ft.dist, torch.zeros_like(ft.dist), rho, jac)


class TipAlignment(TaskVariable):
    """``y_f = <n(tip), z_tip>`` per fingertip, target -1, precision ``w (1 - f(tip))``.

    With ``ctx.tip_scale`` `(B, 3)` the precision is ``w (1 - f(tip)) s_tip``.
    """

    name = "tip_alignment"

    def evaluate(self, ctx, robot):
        """Value, target, precision and Jacobian for the batch (see the class docstring)."""
        idx = robot.index(*robot_tips(robot))
        ft = ctx.at(*idx)
        z = ctx.kin.z[:, idx]
        y = (ft.n * z).sum(-1)
        dz = (ft.n.unsqueeze(-1) * ctx.kin.jac_z[:, idx]).sum(-2)
        dx = ((ft.dn.transpose(-1, -2) @ z.unsqueeze(-1)) * ctx.kin.jac_pos[:, idx]).sum(-2)
        rho = _tip_weight(self.weight, ft.f, ctx.tip_scale)
        return TaskEval(y, torch.full_like(y, -1.0), rho, dz + dx)


class TipSite(TaskVariable):
    """``y = tip position`` per fingertip, target its site, precision ``w s (1 - f(tip))``.

    ``s`` is the per-robot scale ``ctx.site_scale``; without ``ctx.sites`` the rows have
    precision 0 (and target = value), so they add nothing.
    """

    name = "tip_site"

    def evaluate(self, ctx, robot):
        """Value, target, precision and Jacobian for the batch (see the class docstring)."""
        idx = robot.index(*robot_tips(robot))
        pos = ctx.kin.pos[:, idx].flatten(1)  # (B, 9)
        jac = ctx.kin.jac_pos[:, idx].flatten(1, 2)  # (B, 9, Q)
        if ctx.sites is None:
            return TaskEval(pos, pos, torch.zeros_like(pos), jac)
        ft = ctx.at(*idx)
        rho = self.weight * ctx.site_scale[:, None] * (1.0 - ft.f).clamp_min(0.0)  # (B, 3)
        rho = rho.repeat_interleave(3, dim=1)
        return TaskEval(pos, ctx.sites.flatten(1), rho, jac)


class FingerOpposition(TaskVariable):
    """``c = sum_tips z_tip`` (``y_o = |c|``), target 0, precision ``w f(y_h)``."""

    name = "opposition"

    def evaluate(self, ctx, robot):
        """Value, target, precision and Jacobian for the batch (see the class docstring)."""
        idx = robot.index(*robot_tips(robot))
        c = ctx.kin.z[:, idx].sum(1)
        jac = ctx.kin.jac_z[:, idx].sum(1)
        fh = ctx.at(robot.index("palm")[0]).f[:, 0]
        rho = (self.weight * fh.clamp(0.0, 1.0))[:, None].expand_as(c)
        return TaskEval(c, torch.zeros_like(c), rho, jac)


class HandPosture(TaskVariable):
    """Hand joints towards an open posture far from the object: precision ``w f(y_h)``.

    Arm joints get a small constant pull towards ``arm_posture`` (weight ``arm_weight``),
    which only resolves the arm's redundancy.
    """

    name = "posture"

    def __init__(self, weight: float, open_q: torch.Tensor, arm_weight: float, n_arm: int):
        super().__init__(weight)
        self.open_q = open_q
        self.arm_weight = float(arm_weight)
        self.n_arm = n_arm
        self._open_on: dict[tuple[torch.dtype, torch.device], torch.Tensor] = {}

    def posture_on(self, like: torch.Tensor) -> torch.Tensor:
        """``open_q`` `(Q,)` on ``like``'s dtype/device, converted once and memoised (shared).

        ``open_q`` is fixed once the task is built: its copies are not refreshed.
        """
        key = (like.dtype, like.device)
        t = self._open_on.get(key)
        if t is None:
            t = self._open_on[key] = self.open_q.to(like)
        return t

    def evaluate(self, ctx, robot):
        """Value, target, precision and Jacobian for the batch (see the class docstring)."""
        q = ctx.q
        fh = ctx.at(robot.index("palm")[0]).f[:, 0].clamp(0.0, 1.0)
        rho = torch.empty_like(q)
        rho[:, : self.n_arm] = self.arm_weight
        rho[:, self.n_arm :] = (self.weight * fh)[:, None]
        eye = torch.eye(q.shape[-1], dtype=q.dtype, device=q.device).expand(q.shape[0], -1, -1)
        return TaskEval(q, self.posture_on(q).expand_as(q), rho, eye)


class JointLimits(TaskVariable):
    """Soft hinges ``y = h(q - lo - m) - h(hi - m - q)`` per joint (``h`` = smooth min(., 0)).

    Target 0; ``m`` is the margin and ``width`` the hinge's smoothing (radians).
    """

    name = "joint_limits"

    def __init__(self, weight: float, margin: float, width: float) -> None:
        super().__init__(weight)
        self.margin = float(margin)
        self.width = float(width)

    def evaluate(self, ctx, robot):
        """Value, target, precision and Jacobian for the batch (see the class docstring)."""
        q = ctx.q
        below, d_below = soft_hinge(q - ctx.lower - self.margin, self.width)
        above, d_above = soft_hinge(ctx.upper - self.margin - q, self.width)
        y = below - above
        jac = torch.diag_embed(d_below + d_above)
        return TaskEval(y, torch.zeros_like(y), torch.full_like(y, self.weight), jac)


class _ProbeHinge(TaskVariable):
    """Base of the collision variables: a soft hinge on a clearance of named hand probes."""

    def __init__(self, weight: float, margin: float, width: float, points: list[str]) -> None:
        super().__init__(weight)
        self.margin = float(margin)
        self.width = float(width)
        self.points = points


class TableCollision(_ProbeHinge):
    """Hand probes above the table: ``y = h(z - r - table - m)`` (soft hinge), target 0."""

    name = "table"

    def evaluate(self, ctx, robot):
        """Value, target, precision and Jacobian for the batch (see the class docstring)."""
        idx = robot.index(*self.points)
        r = robot.radii(ctx.q)[idx]
        gap = ctx.kin.pos[:, idx, 2] - r - ctx.table_height - self.margin
        y, dy = soft_hinge(gap, self.width)
        jac = ctx.kin.jac_pos[:, idx, 2] * dy.unsqueeze(-1)
        return TaskEval(y, torch.zeros_like(y), torch.full_like(y, self.weight), jac)


class ObjectCollision(_ProbeHinge):
    """Non-tip probes outside the object: ``y = h(f/sigma - r - m)`` (soft hinge), target 0."""

    name = "object"

    def evaluate(self, ctx, robot):
        """Value, target, precision and Jacobian for the batch (see the class docstring)."""
        idx = robot.index(*self.points)
        fo = ctx.at(*idx)
        r = robot.radii(ctx.q)[idx]
        y, dy = soft_hinge(fo.dist - r - self.margin, self.width)
        jac = (fo.ddist.unsqueeze(-1) * ctx.kin.jac_pos[:, idx]).sum(-2) * dy.unsqueeze(-1)
        return TaskEval(y, torch.zeros_like(y), torch.full_like(y, self.weight), jac)


def robot_tips(robot) -> tuple[str, ...]:
    """Names of the fingertip points of ``robot`` (``*_tip``)."""
    return tuple(n for n in robot.point_names if n.endswith("_tip"))
