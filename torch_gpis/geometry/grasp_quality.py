"""Grasp quality from contacts: force closure and the Ferrari-Canny epsilon metric.

A contact ``i`` at point ``p_i`` with *inward* unit normal ``n_i`` (pointing into the object) and
Coulomb friction ``mu`` can push with any force in its friction cone. The cone is approximated
by ``m`` edge forces ``f_ij = n_i + mu t_ij`` (``t_ij`` unit tangents evenly around ``n_i``), each
scaled to unit normal component. Each edge force gives a primitive wrench

    ``w_ij = (f_ij, (p_i - c) x f_ij / rho)``

about the reference point ``c`` (the object's estimated centre), with torques divided by the
torque scale ``rho`` (a length, by default the largest contact distance from ``c``) so forces
and torques are commensurate and the metric does not depend on the unit of length.

The grasp wrench space is the convex hull of all primitive wrenches (Ferrari and Canny's L1
space: the sum of normal forces is at most 1). The grasp is in *force closure* when the origin
lies strictly inside that hull, and its quality ``epsilon`` is the radius of the largest ball
around the origin inside the hull: the smallest wrench, in the worst direction, that unit total
normal force can still resist. ``epsilon = 0`` when the grasp is not in force closure (also when
the wrenches are degenerate, e.g. fewer contacts than the space needs). Planar grasps (``d = 2``)
use wrenches ``(f_x, f_y, tau_z)`` and two cone edges.

The hull is computed by qhull (:class:`scipy.spatial.ConvexHull`, the ``mesh`` extra), one grasp at
a time; the API is batched over grasps with a mask for padded contacts.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from torch_gpis._optional import require
from torch_gpis._validation import check_floating, check_min_dim
from torch_gpis.errors import InputDataError, ShapeError

__all__ = ["epsilon_quality", "force_closure", "primitive_wrenches"]


def _tangents(n: torch.Tensor, m: int) -> torch.Tensor:
    """Unit tangents `(..., m, 3)` evenly spaced around unit normals `(..., 3)`."""
    # A helper axis not parallel to n: the world axis of n's smallest component.
    helper = torch.zeros_like(n).scatter_(-1, n.abs().argmin(-1, keepdim=True), 1.0)
    t1 = torch.linalg.cross(n, helper)
    t1 = t1 / t1.norm(dim=-1, keepdim=True)
    t2 = torch.linalg.cross(n, t1)
    ang = torch.arange(m, dtype=n.dtype, device=n.device) * (2 * math.pi / m)
    return ang.cos()[:, None] * t1[..., None, :] + ang.sin()[:, None] * t2[..., None, :]


def primitive_wrenches(
    points: torch.Tensor,
    normals: torch.Tensor,
    friction: float,
    center: torch.Tensor | None = None,
    torque_scale: torch.Tensor | float | None = None,
    edges: int = 8,
    mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Primitive wrenches of the linearised friction cones.

    Args:
        points: Contact points `(..., K, d)`, ``d`` in {2, 3}.
        normals: Inward unit contact normals `(..., K, d)` (into the object).
        friction: Coulomb friction coefficient ``mu >= 0``.
        center: Torque reference `(..., d)`; default the mean of the (unmasked) contacts.
        torque_scale: ``rho`` (float or `(...)`); default the largest contact distance from
            ``center``.
        edges: Friction-cone edges per contact (3-D; planar cones always have 2).
        mask: `(..., K)` bool, False for padded contacts.

    Returns:
        Wrenches `(..., K * m, w)` (``w`` = 3 for ``d = 2``, 6 for ``d = 3``) and their mask
        `(..., K * m)`.
    """
    check_floating("points", points)
    check_min_dim("points", points, 2, "(..., K, d)")
    d = points.shape[-1]
    if d not in (2, 3):
        raise ShapeError(f"points must be 2-D or 3-D contacts, got d = {d}")
    if normals.shape != points.shape:
        raise ShapeError(f"normals must have the shape of points {tuple(points.shape)}, got "
                         f"{tuple(normals.shape)}")  # fmt: skip
    if not (math.isfinite(friction) and friction >= 0):
        raise InputDataError(f"friction must be a finite number >= 0, got {friction}")
    if edges < 3:
        raise InputDataError(f"edges must be at least 3, got {edges}")
    lead, K = points.shape[:-2], points.shape[-2]
    if mask is None:
        mask = torch.ones(lead + (K,), dtype=torch.bool, device=points.device)
    elif mask.shape != lead + (K,):
        raise ShapeError(f"mask must have shape {tuple(lead + (K,))}, got {tuple(mask.shape)}")
    w8 = mask.to(points.dtype)[..., None]
    p = torch.where(mask[..., None], points, torch.zeros_like(points))
    n = torch.where(mask[..., None], normals, torch.ones_like(normals) / math.sqrt(d))
    if not bool(torch.isfinite(p).all()) or not bool(torch.isfinite(n).all()):
        raise InputDataError("points and normals must be finite at unmasked contacts")
    norm = n.norm(dim=-1, keepdim=True)
    if bool((norm < 1e-9).any()):
        raise InputDataError("normals must be non-zero at unmasked contacts")
    n = n / norm
    count = w8.sum(-2).clamp_min(1.0)
    if center is None:
        center = (p * w8).sum(-2) / count
    r = p - center[..., None, :]
    if torque_scale is None:
        dist = r.norm(dim=-1) * mask
        rho = dist.amax(-1) if K > 0 else dist.new_zeros(lead)  # no contacts: epsilon 0 anyway
        rho = rho.clamp_min(torch.finfo(p.dtype).tiny)
    else:
        rho = torch.as_tensor(torque_scale, dtype=p.dtype, device=p.device)
        if bool((rho <= 0).any()):
            raise InputDataError("torque_scale must be positive")
        rho = rho.expand(lead)
    if d == 3:
        t = _tangents(n, edges)  # (..., K, m, 3)
        f = n[..., None, :] + friction * t
        tau = torch.linalg.cross(r[..., None, :].expand_as(f), f)
    else:
        t = torch.stack([-n[..., 1], n[..., 0]], -1)  # (..., K, 2)
        f = n[..., None, :] + friction * torch.stack([t, -t], -2)  # (..., K, 2, 2)
        rr = r[..., None, :]
        tau = (rr[..., 0] * f[..., 1] - rr[..., 1] * f[..., 0])[..., None]
    wr = torch.cat([f, tau / rho[..., None, None, None]], -1)  # (..., K, m, w)
    m = wr.shape[-2]
    wmask = mask[..., None].expand(lead + (K, m))
    return wr.reshape(lead + (K * m, wr.shape[-1])), wmask.reshape(lead + (K * m,))


def _epsilon_one(w: np.ndarray) -> float:
    """Ferrari-Canny epsilon of one wrench set `(P, w)`: 0 unless the origin is inside."""
    spatial = require("scipy.spatial", extra="mesh")
    ConvexHull, QhullError = spatial.ConvexHull, spatial.QhullError  # noqa: N806

    if w.shape[0] <= w.shape[1]:
        return 0.0  # too few wrenches to span the space
    try:
        hull = ConvexHull(w)
    except (QhullError, ValueError):
        return 0.0  # degenerate: the wrenches lie in a lower-dimensional subspace
    # Facets: normal . x + offset <= 0 inside, unit normals; distance of the origin = -offset.
    dist = -hull.equations[:, -1]
    return float(max(dist.min(), 0.0))


def epsilon_quality(
    points: torch.Tensor,
    normals: torch.Tensor,
    friction: float,
    center: torch.Tensor | None = None,
    torque_scale: torch.Tensor | float | None = None,
    edges: int = 8,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Ferrari-Canny epsilon (L1 grasp wrench space) per grasp.

    Args: as :func:`primitive_wrenches`.

    Returns:
        ``epsilon`` `(...)` in the dtype and device of ``points``; 0 where the grasp is not in
        force closure. Not differentiable (qhull).
    """
    wr, wm = primitive_wrenches(points, normals, friction, center, torque_scale, edges, mask)
    lead = wr.shape[:-2]
    count = math.prod(lead)
    flat = wr.detach().reshape(count, *wr.shape[-2:]).cpu().double().numpy()
    fm = wm.reshape(count, wm.shape[-1]).cpu().numpy()
    eps = [_epsilon_one(flat[i][fm[i]]) for i in range(flat.shape[0])]
    return torch.tensor(eps, dtype=points.dtype, device=points.device).reshape(lead)


def force_closure(
    points: torch.Tensor,
    normals: torch.Tensor,
    friction: float,
    edges: int = 8,
    mask: torch.Tensor | None = None,
    tol: float = 1e-9,
) -> torch.Tensor:
    """Bool `(...)`: the origin lies strictly inside the grasp wrench space (``epsilon > tol``)."""
    return epsilon_quality(points, normals, friction, edges=edges, mask=mask) > tol
