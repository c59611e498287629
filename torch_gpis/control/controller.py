"""The batched reach-and-grasp step: all task variables, one regularised least-squares solve.

Each step solves, for all ``B`` robots at once (docs/model.md, paper Sec. III-B),

    ``min_dq  sum_i |y_i* - y_i - J_i dq|^2_{rho_i}  +  |dq - v|^2_H  +  |dq|^2_D``

i.e. ``dq = (sum_i J_i^T rho_i J_i + H + D)^-1 (sum_i J_i^T rho_i (y_i* - y_i) + H v)``, by one
batched factorisation. ``dq`` is the joint motion of this step (a velocity times the
step time, which is 1). The *dynamic* form (the paper's) penalises the acceleration
``a = dq - v`` against the current velocity ``v`` (the previous step) with weight ``H``; the
*kinematic* form is the special case ``v = 0``, where ``H`` regularises the step itself. ``D`` is
a small damping that keeps the dynamic form from coasting. The controller reads the object only
through :class:`~torch_gpis.potential.Potential` (value, gradient, Hessian), one call per step.

Safety: the step is scaled down (per robot, direction kept) so that no joint moves more than
``max_step`` radians, and the new configuration is clamped to the joint limits (the soft
joint-limit variable keeps it inside a margin; the clamp only catches the remainder).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch

from torch_gpis._validation import check_same_device_dtype
from torch_gpis.control.fused import WEIGHTS, FusedTasks
from torch_gpis.control.robot import FINGERS, Robot
from torch_gpis.control.tasks import (
    Field,
    FingerOpposition,
    HandPosture,
    JointLimits,
    ObjectCollision,
    PalmAxis,
    PalmPosition,
    StepContext,
    TableCollision,
    TaskEval,
    TaskVariable,
    TipAlignment,
    TipPotential,
    TipSite,
    robot_tips,
)
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.potential import Potential

#: Hand points kept above the table.
TABLE_POINTS = (
    [f"{f}_tip" for f in FINGERS]
    + [f"{f}_{p}" for f in FINGERS for p in ("proximal_pad", "distal_pad", "knuckle", "middle",
                                             "proximal_back", "end")]
    + [f"palm_corner_{i}" for i in range(4)] + [f"palm_base_{i}" for i in range(4)] + ["wrist"]
)  # fmt: skip
#: Non-tip hand points kept out of the object (the distal pads and finger ends may touch it).
OBJECT_POINTS = (
    ["palm", "wrist"] + [f"palm_corner_{i}" for i in range(4)]
    + [f"{f}_{p}" for f in FINGERS for p in ("knuckle", "proximal_pad", "proximal_back",
                                             "middle")]
)  # fmt: skip


@dataclass
class ControllerConfig:
    """Weights (precision scales), margins and step settings.

    Units: residuals of position-like variables are metres, of alignments dimensionless, of
    joints radians; weights are chosen so that a centimetre of palm or tip error weighs about
    as much as a tenth of alignment error.

    The precision weights (``palm``, ``palm_axis``, ``tip``, ``align``, ``opposition``,
    ``posture``, ``arm_posture``, ``joint_limits``, ``table``, ``object``) may be 0-d tensors
    that require grad: the default (fused) step is then differentiable with respect to them
    (see :func:`~torch_gpis.control.rollout.rollout` with ``differentiable=True``).

    Attributes:
        palm: Palm position weight (times ``f(y_h)``).
        palm_step: Length of the palm attractor's step, metres.
        palm_axis: Palm axis weight (times ``f(y_h)``).
        tip: Fingertip potential weight (times ``1 - f(tip)``, and the per-tip ``tip_scale``
            passed to :meth:`ReachGraspController.step`, if any).
        align: Fingertip alignment weight (times ``1 - f(tip)``, and ``tip_scale`` likewise).
        opposition: Finger opposition weight (times ``f(y_h)``).
        site: Grasp-site weight (times ``1 - f(tip)`` and the per-robot scale the caller passes
            with the sites to :meth:`ReachGraspController.step`; without sites it is unused).
        posture: Hand-opening weight (times ``f(y_h)``).
        arm_posture: Constant pull of the arm towards its start posture (redundancy only).
        joint_limits, joint_margin, joint_width: Joint-limit weight, margin and soft-hinge
            width (radians).
        table, table_margin: Table weight and clearance (metres).
        object, object_margin: Object-collision weight and clearance (metres).
        contact_width: Soft-hinge width of the table and object variables (metres).
        grad_floor: ``g0`` of the soft normalisation (gradient magnitude treated as "flat").
        far_field: ``(f_lo, f_hi)``: with approach points, the palm heads for them rather than
            down the gradient as ``f(y_h)`` rises from ``f_lo`` to ``f_hi``.
        table_height: Height of the table top (metres, world z).
        H: Acceleration (dynamic) or step (kinematic) weight: a float or `(Q,)` diagonal.
        damping: ``D``, float or `(Q,)`.
        dynamic: Use the paper's dynamic form (else the kinematic form ``v = 0``).
        max_step: Largest joint motion per step, radians.
        open_hand: Open hand posture (7 hand joints: knuckle, then proximal/distal per finger).
        reverse_cos: A step whose cosine with the previous one is below this reverses it: the
            linearisation overshot, so that robot's ``H`` and ``D`` grow.
        damping_grow: Factor of that growth (doubling halves the next step's length about).
        damping_relax: Factor towards 1 otherwise (relaxes a grown damping within ~20 steps).
        damping_max: Cap of the multiplier (keeps the system well conditioned, never frozen).
    """

    palm: float = 1.0
    palm_step: float = 0.01
    palm_axis: float = 0.02
    tip: float = 30.0
    align: float = 0.01
    opposition: float = 0.01
    site: float = 30.0
    posture: float = 0.01
    arm_posture: float = 1e-5
    joint_limits: float = 1.0
    joint_margin: float = 0.05
    joint_width: float = 0.02
    table: float = 30.0
    table_margin: float = 0.005
    object: float = 30.0
    object_margin: float = 0.002
    contact_width: float = 0.003
    grad_floor: float = 1e-3
    far_field: tuple[float, float] = (0.6, 0.95)
    table_height: float = 0.0
    H: float | torch.Tensor = 2e-3
    damping: float | torch.Tensor = 2e-4
    dynamic: bool = True
    max_step: float = 0.05
    open_hand: tuple[float, ...] = field(
        default_factory=lambda: (1.0472, -0.3, 0.3, -0.3, 0.3, -0.3, 0.3)
    )
    reverse_cos: float = -0.5
    damping_grow: float = 2.0
    damping_relax: float = 0.8
    damping_max: float = 1e4


@dataclass
class StepResult:
    """Outcome of one controller step.

    Attributes:
        q: New joints `(B, Q)`.
        dq: The joint step taken `(B, Q)` (the new velocity).
        errors: Task name -> ``|y* - y|`` `(B,)` before the step.
        costs: Task name -> ``sum rho (y* - y)^2`` `(B,)` before the step.
        tip_distance: Fingertip distance estimates ``f / sigma`` `(B, 3)` before the step.
        damping_scale: Per-robot damping multipliers `(B,)` for the next step.
    """

    q: torch.Tensor
    dq: torch.Tensor
    errors: dict[str, torch.Tensor]
    costs: dict[str, torch.Tensor]
    tip_distance: torch.Tensor
    damping_scale: torch.Tensor


def _posture(robot: Robot, cfg: ControllerConfig) -> tuple[torch.Tensor, int]:
    """Posture target `(Q,)` (home arm, open hand) and the number of arm joints."""
    n_arm = sum(n.startswith("arm_") for n in robot.joint_names)
    posture = robot.home()
    posture[n_arm:] = torch.tensor(cfg.open_hand, dtype=posture.dtype)
    return posture, n_arm


def default_tasks(robot: Robot, cfg: ControllerConfig) -> list[TaskVariable]:
    """The paper's task variables plus limits, collisions and posture."""
    posture, n_arm = _posture(robot, cfg)
    return [
        PalmPosition(cfg.palm, cfg.palm_step),
        PalmAxis(cfg.palm_axis),
        TipPotential(cfg.tip),
        TipAlignment(cfg.align),
        FingerOpposition(cfg.opposition),
        HandPosture(cfg.posture, posture, cfg.arm_posture, n_arm),
        JointLimits(cfg.joint_limits, cfg.joint_margin, cfg.joint_width),
        TableCollision(cfg.table, cfg.table_margin, cfg.contact_width, TABLE_POINTS),
        ObjectCollision(cfg.object, cfg.object_margin, cfg.contact_width, OBJECT_POINTS),
        TipSite(cfg.site),
    ]


def _diag(value: float | torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    t = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    return t.expand(like.shape[-1]) if t.dim() == 0 else t


class ReachGraspController:
    """Batched reach-and-grasp controller driven by an implicit shape potential.

    With the default tasks, :meth:`step` evaluates them all at once
    (:class:`~torch_gpis.control.fused.FusedTasks`); with a custom list it evaluates each
    :class:`TaskVariable` (:meth:`context`, :meth:`evaluate`, :meth:`solve`). Both give the
    same step. The configuration is read when the controller is built (weights, margins, index
    maps and constants are prepared once); build a new controller to change it.

    Args:
        robot: The robot's kinematics.
        config: Weights and settings (default :class:`ControllerConfig`).
        tasks: Task variables (default :func:`default_tasks`).
    """

    def __init__(
        self,
        robot: Robot,
        config: ControllerConfig | None = None,
        tasks: list[TaskVariable] | None = None,
    ) -> None:
        self.robot = robot
        self.config = config if config is not None else ControllerConfig()
        # The task variables take float weights; tensor weights (to differentiate the step
        # with respect to them) are read by the fused path from the config itself.
        floats = {
            w: float(getattr(self.config, w).detach())
            for w in WEIGHTS
            if isinstance(getattr(self.config, w), torch.Tensor)
        }
        if floats and tasks is not None:
            raise InputDataError(
                f"`config` weights {sorted(floats)} are tensors, which only the default tasks "
                "(`tasks=None`) support"
            )
        self.tasks = (
            tasks if tasks is not None else default_tasks(robot, replace(self.config, **floats))
        )
        names = set(robot.point_names)
        # Points where the potential is needed: palm, tips and the object-collision probes.
        wanted = ["palm", *robot_tips(robot), *[p for p in OBJECT_POINTS if p in names]]
        self.field_points = robot.index(*dict.fromkeys(wanted))
        self.field_index = {p: i for i, p in enumerate(self.field_points)}
        self.fused: FusedTasks | None = None
        if tasks is None:
            posture, n_arm = _posture(robot, self.config)
            self.fused = FusedTasks(
                robot,
                self.config,
                self.field_points,
                [p for p in TABLE_POINTS if p in names],
                [p for p in OBJECT_POINTS if p in names],
                posture,
                n_arm,
            )
        self._field_index_t: dict[torch.device, torch.Tensor] = {}
        self._consts: dict[tuple[torch.dtype, torch.device], tuple[torch.Tensor, ...]] = {}

    def _step_consts(self, q: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``H``, ``H + D`` and the joint limits on ``q``'s dtype/device (memoised)."""
        key = (q.dtype, q.device)
        if key not in self._consts:
            h = _diag(self.config.H, q)
            lo, hi = self.robot.limits(q)
            self._consts[key] = (h, h + _diag(self.config.damping, q), lo, hi)
        return self._consts[key]

    def context(
        self,
        potential: Potential,
        q: torch.Tensor,
        approach: torch.Tensor | None = None,
        sites: torch.Tensor | None = None,
        site_scale: torch.Tensor | None = None,
        tip_scale: torch.Tensor | None = None,
    ) -> StepContext:
        """Kinematics and potential at ``q`` `(B, Q)`: the input of every task variable."""
        kin = self.robot.forward(q)
        f, g, h = potential.mean_grad_hess(kin.pos[:, self.field_points])
        return self._context(q, kin, (f, g, h), approach, sites, site_scale, tip_scale)

    def _check_sites(self, q, sites, site_scale) -> None:
        if (sites is None) != (site_scale is None):
            raise InputDataError("`sites` and `site_scale` must be given together")
        if sites is None:
            return
        check_same_device_dtype("sites", sites, "q", q)
        check_same_device_dtype("site_scale", site_scale, "q", q)
        if sites.shape != (q.shape[0], 3, 3) or site_scale.shape != (q.shape[0],):
            raise ShapeError(
                f"`sites` must have shape (B, 3, 3) and `site_scale` (B,) with B = {q.shape[0]}, "
                f"got {tuple(sites.shape)} and {tuple(site_scale.shape)}"
            )

    def _check_tip_scale(self, q, tip_scale) -> None:
        if tip_scale is None:
            return
        check_same_device_dtype("tip_scale", tip_scale, "q", q)
        if tip_scale.shape != (q.shape[0], 3):
            raise ShapeError(
                f"`tip_scale` must have shape (B, 3) = {(q.shape[0], 3)}, got "
                f"{tuple(tip_scale.shape)}"
            )
        if not bool((torch.isfinite(tip_scale) & (tip_scale >= 0)).all()):
            raise InputDataError("`tip_scale` must be finite and >= 0 (a precision factor)")

    def _check_inputs(self, q, fgh, approach, velocity) -> None:
        if approach is not None:
            check_same_device_dtype("approach", approach, "q", q)
            if approach.shape != (q.shape[0], 3):
                raise ShapeError(
                    f"`approach` must have shape (B, 3) = {(q.shape[0], 3)}, got "
                    f"{tuple(approach.shape)}"
                )
        if velocity is not None:
            check_same_device_dtype("velocity", velocity, "q", q)
            if velocity.shape != q.shape:
                raise ShapeError(
                    f"`velocity` must have the shape of q {tuple(q.shape)}, got "
                    f"{tuple(velocity.shape)}"
                )
        f = fgh[0]
        if f.shape != (q.shape[0], len(self.field_points)):
            raise ShapeError(
                "the potential must map queries (B, M, 3) to values (B, M); got values of shape "
                f"{tuple(f.shape)} for queries {(q.shape[0], len(self.field_points), 3)} (is its "
                "batch shape (B,) or ()?)"
            )

    def _context(
        self, q, kin, fgh, approach, sites=None, site_scale=None, tip_scale=None
    ) -> StepContext:
        self._check_inputs(q, fgh, approach, None)
        self._check_sites(q, sites, site_scale)
        self._check_tip_scale(q, tip_scale)
        f, g, h = fgh
        lo, hi = self.robot.limits(q)
        return StepContext(
            q=q,
            kin=kin,
            field=Field.from_potential(f, g, h, self.config.grad_floor),
            field_index=self.field_index,
            lower=lo,
            upper=hi,
            approach=approach,
            table_height=self.config.table_height,
            config=self.config,
            sites=sites,
            site_scale=site_scale,
            tip_scale=tip_scale,
        )

    def evaluate(self, ctx: StepContext) -> dict[str, TaskEval]:
        """All task variables at ``ctx``."""
        return {t.name: t.evaluate(ctx, self.robot) for t in self.tasks}

    def solve(
        self,
        evals: dict[str, TaskEval],
        q: torch.Tensor,
        velocity: torch.Tensor | None,
        scale: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The regularised weighted least-squares step `(B, Q)` for all robots at once.

        Args:
            evals: Evaluated task variables.
            q: Joints `(B, Q)`.
            velocity: Previous step `(B, Q)` or None.
            scale: Per-robot multiplier `(B,)` of ``H`` and ``D`` (adaptive damping) or None.
        """
        jac = torch.cat([e.jac for e in evals.values()], dim=1)  # (B, R, Q)
        rho = torch.cat([e.precision for e in evals.values()], dim=1)  # (B, R)
        err = torch.cat([e.target - e.value for e in evals.values()], dim=1)
        a = jac.transpose(-1, -2) @ (rho.unsqueeze(-1) * jac)
        b = (jac.transpose(-1, -2) @ (rho * err).unsqueeze(-1)).squeeze(-1)
        return self._regularised_solve(a, b, q, velocity, scale)

    def _regularised_solve(self, a, b, q, velocity, scale) -> torch.Tensor:
        """``(A + H + D)^-1 (b + H v)``, clipped to ``max_step``; ``a`` is modified in place."""
        cfg = self.config
        h, hd, _, _ = self._step_consts(q)
        if scale is not None:
            h, hd = h * scale[:, None], hd * scale[:, None]
        a.diagonal(dim1=-2, dim2=-1).add_(hd)
        if cfg.dynamic and velocity is not None:
            b = b + h * velocity
        # LU rather than Cholesky: the matrix is SPD (H + D > 0) either way, and torch's CPU
        # Cholesky carries a large fixed cost per call that dominates small batches.
        lu, piv, info = torch.linalg.lu_factor_ex(a)
        dq = torch.linalg.lu_solve(lu, piv, b.unsqueeze(-1)).squeeze(-1)
        if bool((info != 0).any()):  # only reachable with a non-positive H + D
            dq = torch.linalg.lstsq(a, b.unsqueeze(-1)).solution.squeeze(-1)
        scale = (cfg.max_step / dq.abs().amax(-1, keepdim=True).clamp_min(1e-12)).clamp(max=1.0)
        return dq * scale

    def step(
        self,
        potential: Potential,
        q: torch.Tensor,
        velocity: torch.Tensor | None = None,
        approach: torch.Tensor | None = None,
        damping_scale: torch.Tensor | None = None,
        sites: torch.Tensor | None = None,
        site_scale: torch.Tensor | None = None,
        tip_scale: torch.Tensor | None = None,
    ) -> StepResult:
        """One control step for ``B`` robots.

        Adaptive damping (Levenberg-Marquardt style, no extra evaluation): a step that reverses
        the previous one (cosine < ``-0.5``) means the linearisation overshot (sharp box edges
        make the normals' Jacobian stiff), so that robot's ``H`` and ``D`` are doubled for the
        next step; otherwise the multiplier relaxes by 0.8 towards 1. Pass the returned
        ``damping_scale`` back in to carry it over.

        Args:
            potential: The object's potential, batch shape `(B,)` or `()`.
            q: Joints `(B, Q)`.
            velocity: The previous step `(B, Q)` (dynamic form), or None (treated as zero).
            approach: Optional approach points `(B, 3)` used where the potential is flat.
            damping_scale: Per-robot damping multipliers `(B,)` from the previous step, or None.
            sites: Optional fingertip sites `(B, 3, 3)` (:class:`~torch_gpis.control.tasks.
                TipSite`; tips in ``robot_tips`` order).
            site_scale: With ``sites``, the per-robot scale `(B,)` of
                ``ControllerConfig.site`` (0 turns a robot's sites off).
            tip_scale: Optional per-robot, per-tip factors `(B, 3)` (>= 0, tips in
                ``robot_tips`` order) of the precisions of the tip-potential and
                tip-alignment variables (``ControllerConfig.tip`` and ``align`` times
                ``1 - f(tip)`` times the factor): an uncertainty-aware grasp passes a
                factor that falls with the posterior variance at the tip
                (docs/episodes.md#uncertainty-aware-tips). None: no factor, the step is
                bit-identical to one without the argument (so is a factor of exactly 1).

        Returns:
            A :class:`StepResult` with the new joints and per-task diagnostics.
        """
        if self.fused is None:
            return self._step_tasks(potential, q, velocity, approach, damping_scale, sites,
                                    site_scale, tip_scale)  # fmt: skip
        kin = self.robot.kinematics(q)
        dev = q.device
        if dev not in self._field_index_t:
            self._field_index_t[dev] = torch.tensor(self.field_points, device=dev)
        fgh = potential.mean_grad_hess(kin.pos[:, self._field_index_t[dev]])
        self._check_inputs(q, fgh, approach, velocity)
        self._check_sites(q, sites, site_scale)
        self._check_tip_scale(q, tip_scale)
        a, b, res, rho, tips = self.fused.normal_equations(q, kin, fgh, approach, sites,
                                                           site_scale, tip_scale)  # fmt: skip
        dq = self._regularised_solve(a, b, q, velocity, damping_scale)
        errors, costs = self.fused.diagnostics(res, rho)
        return self._finish(q, dq, velocity, damping_scale, errors, costs, tips)

    def _step_tasks(
        self,
        potential,
        q,
        velocity,
        approach,
        damping_scale,
        sites=None,
        site_scale=None,
        tip_scale=None,
    ) -> StepResult:
        """:meth:`step` through the individual task variables."""
        ctx = self.context(potential, q, approach, sites, site_scale, tip_scale)
        evals = self.evaluate(ctx)
        self._check_inputs(q, (ctx.field.f,), approach, velocity)
        dq = self.solve(evals, q, velocity, damping_scale)
        tips = ctx.at(*self.robot.index(*robot_tips(self.robot))).dist
        errors = {k: e.error() for k, e in evals.items()}
        costs = {k: e.cost() for k, e in evals.items()}
        return self._finish(q, dq, velocity, damping_scale, errors, costs, tips)

    def _finish(self, q, dq, velocity, damping_scale, errors, costs, tips) -> StepResult:
        """Clamp to the joint limits and update the adaptive damping."""
        cfg = self.config
        _, _, lo, hi = self._step_consts(q)
        q_new = torch.minimum(torch.maximum(q + dq, lo), hi)
        scale = torch.ones_like(q[:, 0]) if damping_scale is None else damping_scale
        if velocity is not None:
            cos = (dq * velocity).sum(-1) / (dq.norm(dim=-1) * velocity.norm(dim=-1) + 1e-12)
            scale = torch.where(
                cos < cfg.reverse_cos, scale * cfg.damping_grow, scale * cfg.damping_relax
            ).clamp(1.0, cfg.damping_max)
        return StepResult(
            q=q_new,
            dq=q_new - q,
            errors=errors,
            costs=costs,
            tip_distance=tips,
            damping_scale=scale,
        )
