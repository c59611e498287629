"""Next-best touch: where a fingertip should touch an object to learn most about its shape.

For a batch of shape estimates (a :class:`~torch_gpis.gp.gpis.Posterior` with batch `(B,)`, one
object each) and the robot's joint state, :func:`touch_targets` returns the ``k`` best touch
targets per object, with their outward normals and scores (docs/episodes.md, *explore*):

1. *Candidates on the estimated surface.* ``candidates`` points evenly spread (a Fibonacci
   lattice) on the sphere of ``radius`` around ``center`` (a sphere holding the object, as the
   camera estimate gives it) are moved onto the mean's zero level by Newton steps along the
   gradient, ``x <- x - f g / |g|^2`` (each step at most ``max_step`` of the radius). A candidate
   counts when it converged (``|f| / |g| <= tolerance``) and stayed within twice the radius.
2. *Scores.* The posterior variance of ``f`` there, divided by ``slope^2`` when the members'
   slopes are given (then a distance variance, m^2, comparable across members): the touch
   removes the most uncertainty where the estimate is least sure. ``policy="integrated"``
   scores a candidate instead by how much a touch there would lower the variance of the whole
   estimated surface (integrated variance reduction, Cohn's active-learning criterion; the
   expected information gain of the issue's wording, for a Gaussian): with ``C`` the joint
   posterior covariance of ``f`` at the ``S`` converged candidates and ``s^2`` a touch's value
   noise, a value observation at candidate ``i`` lowers the variance at ``j`` by
   ``C_ij^2 / (C_ii + s^2)``, and the score is the mean of that over ``j`` (over
   ``slope^2``). A touch at the most uncertain point of a small, isolated patch then ranks
   below one whose neighbourhood on the surface is uncertain as a whole. It needs the
   potential's ``covariance`` (dense GP posteriors; a member without one, such as local
   experts, is scored by its own term ``C_ii^2 / (C_ii + s^2)``, which orders it as
   ``"variance"`` does).
3. *Reachability* (a batched kinematic check, no planning): a fingertip touches by moving along
   the inward normal from a start ``approach`` off the surface; the hand follows behind it along
   the outward normal. A candidate is kept when

   * it lies ``table_clearance`` above the table and the start point does too, and its normal
     does not point down into the table (``n_z >= min_normal_z``);
   * the *free side*: the ray from the candidate along its outward normal, out to
     ``approach + hand_length`` (where the hand is), stays outside the estimate (mean ``> 0``)
     and above the table, so the finger and the hand do not have to pass through the object;
   * the *workspace*: the candidate and the start point lie within ``reach * R`` of the arm's
     shoulder (``shoulder`` frame at the current joints; ``R`` the shoulder-to-fingertip length
     of the stretched arm, from the kinematics) and at least ``min_reach`` from it;
   * the *pad* (with ``facing``, the touching pad's normal of a hand that keeps its
     orientation): the candidate's outward normal points against it within
     ``acos(facing_cos)``. Applied before the choice, so the ``k`` chosen are the best the pad
     can touch: filtered after it, the few best-scoring candidates (often on a top the pad
     cannot face) and the ``separation`` they claim hid every candidate it could.

The ``k`` targets are the best-scoring kept candidates, greedily at least ``separation`` apart
(two touches at one spot teach little more than one). Members with fewer than ``k`` kept
candidates have their remaining rows masked out (``valid`` False, zeros in the tensors).

``policy="random"`` is the baseline of the active choice: the same kept candidates, drawn in
a uniformly random order (a key per candidate from ``generator``) instead of by score, still
greedily ``separation`` apart; the scores reported are still the variances there.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from torch_gpis._validation import check_floating
from torch_gpis.control.robot import TIPS, Robot
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.potential import Potential

__all__ = ["POLICIES", "TouchTargets", "fibonacci_sphere", "project_to_surface", "touch_targets"]

#: How :func:`touch_targets` orders the kept candidates: by the variance there, by the variance
#: a touch there would remove from the whole estimated surface, or uniformly at random.
POLICIES = ("variance", "integrated", "random")


@dataclass
class TouchTargets:
    """The chosen touches of ``B`` objects.

    Attributes:
        points: Targets on the estimated surface `(B, k, 3)`.
        normals: Outward unit normals of the estimate there `(B, k, 3)` (the fingertip moves
            along ``-normals``).
        scores: Their scores `(B, k)` (posterior variance, or with ``policy="integrated"`` the
            mean variance reduction on the surface; over ``slope^2`` when given), descending
            per member (in the drawn order with ``policy="random"``).
        valid: `(B, k)` bool: False for rows without a reachable candidate left.
        candidates: All projected candidates `(B, M, 3)` (for inspection).
        candidate_scores: Their scores `(B, M)`.
        reachable: `(B, M)` bool: converged onto the surface and passed the reachability check.
    """

    points: torch.Tensor
    normals: torch.Tensor
    scores: torch.Tensor
    valid: torch.Tensor
    candidates: torch.Tensor
    candidate_scores: torch.Tensor
    reachable: torch.Tensor


def fibonacci_sphere(n: int, dtype=torch.float64, device=None) -> torch.Tensor:
    """``n`` nearly evenly spread unit vectors `(n, 3)` (Fibonacci lattice)."""
    i = torch.arange(n, dtype=dtype, device=device) + 0.5
    z = 1.0 - 2.0 * i / n
    r = (1.0 - z * z).clamp_min(0.0).sqrt()
    phi = i * (math.pi * (3.0 - math.sqrt(5.0)))
    return torch.stack([r * phi.cos(), r * phi.sin(), z], -1)


def project_to_surface(
    potential: Potential, x: torch.Tensor, steps: int = 10, max_step: float | torch.Tensor = 0.02
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Newton steps of points `(B, M, 3)` onto the zero level of ``potential``'s mean.

    Args:
        potential: Batch `(B,)` potential with ``mean_and_grad``.
        x: Start points `(B, M, 3)`.
        steps: Newton iterations.
        max_step: Largest step length (metres; a float or `(B, 1)`).

    Returns:
        The points `(B, M, 3)`, the remaining distance estimate ``|f| / |g|`` `(B, M)` and the
        unit outward normals ``g / |g|`` there `(B, M, 3)`.
    """
    for _ in range(steps):
        f, g = potential.mean_and_grad(x)
        gg = g.square().sum(-1).clamp_min(1e-18)
        step = -(f / gg)[..., None] * g
        length = step.norm(dim=-1, keepdim=True)
        limit = torch.as_tensor(max_step, dtype=x.dtype, device=x.device)
        limit = limit[..., None] if limit.dim() else limit
        x = x + step * (limit / length.clamp_min(1e-18)).clamp(max=1.0)
    f, g = potential.mean_and_grad(x)
    gn = g.norm(dim=-1)
    return x, f.abs() / gn.clamp_min(1e-18), g / gn.clamp_min(1e-18)[..., None]


def _arm_reach(robot: Robot, shoulder: str, like: torch.Tensor) -> tuple[torch.Tensor, float]:
    """Shoulder positions `(B, 3)` at ``like`` `(B, Q)` and the stretched arm's length."""
    names = robot._chain(like.dtype, like.device).get_frame_names(exclude_fixed=False)
    if shoulder not in names:
        raise InputDataError(f"`shoulder` must name a frame of the robot, got {shoulder!r}")
    row = names.index(shoulder)
    at = robot.frames(like)[row, :, :3, 3]
    zero = torch.zeros_like(like[:1])  # every joint at 0: the arm stretched straight up
    tips = robot.forward(zero, jacobian=False).pos[0, robot.index(*TIPS)]
    length = float((tips - robot.frames(zero)[row, 0, :3, 3]).norm(dim=-1).max())
    return at, length


def _variance_reduction(
    posterior: Potential,
    x: torch.Tensor,
    on: torch.Tensor,
    slope: torch.Tensor | None,
    point_std: float,
) -> torch.Tensor:
    """Mean variance reduction `(B, M)` over the candidates ``on`` `(B, M)` of a touch at each.

    ``C_ij^2 / (C_ii + s^2)`` averaged over the ``j`` marked ``on`` (the converged candidates),
    over ``slope^2`` when given; ``C`` is the joint posterior covariance at ``x`` `(B, M, 3)`.
    """
    s2 = (slope.to(x) * point_std).square()[:, None] if slope is not None else point_std**2
    cov = getattr(posterior, "covariance", None)
    if cov is None:
        raise InputDataError(
            f"policy 'integrated' needs a potential with `covariance`, got "
            f"{type(posterior).__name__}"
        )
    c = cov(x)  # (B, M, M)
    var = c.diagonal(dim1=-2, dim2=-1).clamp_min(0.0)
    w = on.to(x.dtype)
    score = (c.square() * w[:, None, :]).sum(-1) / (var + s2)
    score = score / w.sum(-1, keepdim=True).clamp_min(1.0)
    return score / slope.to(x)[:, None].square() if slope is not None else score


def touch_targets(
    posterior: Potential,
    robot: Robot,
    q: torch.Tensor,
    center: torch.Tensor,
    radius: torch.Tensor,
    k: int = 4,
    *,
    slope: torch.Tensor | None = None,
    table_height: float = 0.0,
    candidates: int = 256,
    newton_steps: int = 10,
    max_step: float = 0.25,
    tolerance: float = 1e-3,
    separation: float = 0.02,
    approach: float = 0.05,
    hand_length: float = 0.10,
    table_clearance: float = 0.01,
    min_normal_z: float = -0.3,
    reach: float = 0.85,
    min_reach: float = 0.25,
    shoulder: str = "arm_2_link",
    ray_samples: int = 8,
    exclude: torch.Tensor | None = None,
    policy: str = "variance",
    generator: torch.Generator | Sequence[torch.Generator | None] | None = None,
    point_std: float = 0.004,
    facing: torch.Tensor | None = None,
    facing_cos: float = 0.5,
) -> TouchTargets:
    """The ``k`` best reachable touch targets per object (see the module docstring).

    Args:
        posterior: Shape estimates, batch `(B,)`, with ``mean_and_grad`` and ``variance``.
        robot: The robot's kinematics.
        q: Joint state `(B, Q)` (the arm's base and shoulder follow from it).
        center: Centres `(B, 3)` of spheres holding the objects.
        radius: Their radii `(B,)` (metres, > 0).
        k: Targets per object.
        slope: Optional slopes `(B,)` of the estimates on their surfaces (scores become
            distance variances).
        table_height: Height of the table top.
        candidates: Candidates per object (``M``).
        newton_steps: Newton iterations of the projection.
        max_step: Largest Newton step as a share of ``radius``.
        tolerance: Largest remaining distance estimate of a converged candidate (metres).
        separation: Smallest distance between two chosen targets of one object (metres).
        approach: The fingertip starts this far off the surface (metres).
        hand_length: The hand extends this far behind the fingertip (metres).
        table_clearance: Clearance above the table of the target and the start (metres).
        min_normal_z: Smallest z component of a target's outward normal.
        reach: Share of the stretched arm's length the targets may be from the shoulder.
        min_reach: Smallest distance of a target from the shoulder (metres).
        shoulder: The frame whose origin is the arm's shoulder.
        ray_samples: Samples of the free-side ray.
        exclude: Optional points `(B, E, 3)` (earlier touches): candidates within
            ``separation`` of them are dropped (pad with far-away points).
        policy: ``"variance"`` (the best scores first), ``"integrated"`` (the largest mean
            variance reduction on the surface first) or ``"random"`` (the kept candidates in a
            uniformly random order: the baseline).
        generator: ``"random"``: one generator for the whole batch, or one per member (a
            member's draws then do not depend on its batch mates; a None entry draws nothing
            and orders that member by score). Default: torch's global generator.
        point_std: ``"integrated"``: a touch's location noise (metres, > 0); its value noise
            is ``(slope * point_std)^2`` (``point_std^2`` without ``slope``).
        facing: Optional pad normals `(B, 3)` (unit): keep only candidates whose outward
            normal ``n`` has ``n . facing <= -facing_cos``.
        facing_cos: Cosine of the largest angle between ``-n`` and ``facing``.

    Returns:
        :class:`TouchTargets`.
    """
    check_floating("q", q)
    batch = tuple(posterior.batch_shape)
    if len(batch) != 1:
        raise ShapeError(f"`posterior` must have batch shape (B,), got {batch}")
    (b,) = batch
    if q.dim() != 2 or q.shape[0] != b:
        raise ShapeError(f"`q` must be (B, Q) with B = {b}, got {tuple(q.shape)}")
    if center.shape != (b, 3) or radius.shape != (b,):
        raise ShapeError(
            f"`center` must be (B, 3) and `radius` (B,), got {tuple(center.shape)}, "
            f"{tuple(radius.shape)}"
        )
    if not bool((radius > 0).all()):
        raise InputDataError("`radius` must be > 0")
    if slope is not None and slope.shape != (b,):
        raise ShapeError(f"`slope` must be (B,), got {tuple(slope.shape)}")
    if not isinstance(k, int) or k < 1:
        raise InputDataError(f"`k` must be an int >= 1, got {k!r}")
    if candidates < k:
        raise InputDataError(f"`candidates` must be >= k = {k}, got {candidates}")
    if policy not in POLICIES:
        raise InputDataError(f"`policy` must be one of {POLICIES}, got {policy!r}")
    if not point_std > 0:
        raise InputDataError(f"`point_std` must be > 0, got {point_std!r}")
    if facing is not None and facing.shape != (b, 3):
        raise ShapeError(f"`facing` must be (B, 3) with B = {b}, got {tuple(facing.shape)}")
    gens = None
    if policy == "random" and isinstance(generator, Sequence):
        gens = list(generator)
        if len(gens) != b:
            raise InputDataError(f"`generator` must give one generator per member ({b}), got "
                                 f"{len(gens)}")  # fmt: skip
    opts = {"dtype": q.dtype, "device": q.device}
    center, radius = center.to(**opts), radius.to(**opts)

    # 1. candidates on the estimated surface
    start = center[:, None] + radius[:, None, None] * fibonacci_sphere(candidates, **opts)
    x, dist, n = project_to_surface(posterior, start, newton_steps, max_step * radius[:, None])
    ok = (dist <= tolerance) & ((x - center[:, None]).norm(dim=-1) <= 2.0 * radius[:, None])

    # 2. scores
    if policy == "integrated":
        score = _variance_reduction(posterior, x, ok, slope, point_std)
    else:
        var = posterior.variance(x)
        score = var / slope.to(**opts)[:, None].square() if slope is not None else var

    # 3. reachability: table, free side, workspace
    above = table_height + table_clearance
    tip0 = x + approach * n
    ok &= (x[..., 2] >= above) & (tip0[..., 2] >= above) & (n[..., 2] >= min_normal_z)
    t = torch.linspace(0.0, 1.0, ray_samples + 1, **opts)[1:] * (approach + hand_length)
    ray = x[..., None, :] + t[:, None] * n[..., None, :]  # (B, M, S, 3)
    free = posterior.mean(ray.reshape(b, -1, 3)).reshape(ray.shape[:-1]) > 0.0
    ok &= free.all(-1) & (ray[..., 2] >= table_height).all(-1)
    base, length = _arm_reach(robot, shoulder, q)
    for p in (x, tip0):
        d = (p - base[:, None]).norm(dim=-1)
        ok &= (d <= reach * length) & (d >= min_reach)

    if facing is not None:
        ok &= (n * facing.to(**opts)[:, None]).sum(-1) <= -facing_cos
    if exclude is not None:
        if exclude.dim() != 3 or exclude.shape[0] != b or exclude.shape[-1] != 3:
            raise ShapeError(f"`exclude` must be (B, E, 3), got {tuple(exclude.shape)}")
        near = (x[:, :, None] - exclude.to(**opts)[:, None]).norm(dim=-1) < separation
        ok &= ~near.any(-1)

    # the k best (or the first k drawn), greedily `separation` apart
    key = score
    if policy == "random":
        m = score.shape[-1]
        if gens is None:
            key = torch.rand(b, m, generator=generator, dtype=score.dtype).to(score.device)
        else:
            key = score.clone()
            for i, g in enumerate(gens):
                if g is not None:
                    key[i] = torch.rand(m, generator=g, dtype=score.dtype).to(score.device)
    remaining = torch.where(ok, key, torch.full_like(key, -math.inf))
    rows = torch.arange(b, device=q.device)
    pts = torch.zeros(b, k, 3, **opts)
    nrm = torch.zeros_like(pts)
    sc = torch.zeros(b, k, **opts)
    valid = torch.zeros(b, k, dtype=torch.bool, device=q.device)
    for j in range(k):
        best = remaining.argmax(-1)
        got = torch.isfinite(remaining[rows, best])
        valid[:, j] = got
        pts[:, j] = torch.where(got[:, None], x[rows, best], 0.0)
        nrm[:, j] = torch.where(got[:, None], n[rows, best], 0.0)
        sc[:, j] = torch.where(got, score[rows, best], 0.0)
        near = (x - x[rows, best][:, None]).norm(dim=-1) < separation
        remaining = torch.where(near & got[:, None], -math.inf, remaining)
    return TouchTargets(pts, nrm, sc, valid, x, score, ok)
