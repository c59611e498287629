"""Shape estimates from what the simulated camera and pads perceive.

Three sources, as in the grasp episodes:

* ``parametric``: the paper's Sec. IV-B pipeline. The object's class is known (the paper's
  colour segmentation "delivers a contour which fits one of the predefined shapes"); its pose
  and size are fitted to the stereo points and a parametric ISP
  (:mod:`torch_gpis.shapes`) is built. Box: yaw and footprint from the minimum-area rectangle
  (robust 2-98 % extents) of the top-face points (estimated normal pointing up), height from
  the top face above the table. Cylinder: algebraic circle fit to the side points' x-y, height
  from the top. Ball: algebraic sphere fit. Any other object is treated as a box around its
  points. Objects stand on the table, so the centre height is half the height.
* ``camera``: a GP conditioned on the stereo observations (points with their triangulation
  covariance as input noise, depth-image normals as soft gradient observations) plus seven
  interior pseudo-observations inside the fitted shape (:func:`interior_points`, valued at
  ``GP_SLOPE`` times their signed distance to the fitted surface):
  one view covers only the object's front, and without them the unseen back drifts to the
  prior (a hollow or too thin estimate, docs/model.md). The unseen back is also
  guessed by symmetry (:func:`mirror_completion`), with inflated noise.
* ``camera+touch``: the same GP, updated online (:meth:`Posterior.update`) with the pads'
  contacts as tactile observations while the hand closes (done by the episode loop).

GP settings: squared-exponential kernel, length scale 0.04 m (about the objects' half size),
variance 1, prior mean 1, potential slope 3 per metre at the surface (a unit normal is observed
as ``grad f = 3 n``), matching ``torch-gpis reach``'s GP.
"""

from __future__ import annotations

import math
from dataclasses import replace

import torch

from torch_gpis.gp.gpis import GPIS, Posterior
from torch_gpis.gp.kernels import SquaredExponential
from torch_gpis.sensing import Observations, stack
from torch_gpis.shapes import Box, Cylinder, ParametricShape, Sphere

SHAPE_SOURCES = ("parametric", "camera", "camera+touch")
GP_LENGTH_SCALE = 0.04
GP_SLOPE = 3.0
INTERIOR_VALUE = -0.1


def _rect_fit(xy: torch.Tensor) -> tuple[torch.Tensor, float, torch.Tensor]:
    """Minimum-area rectangle of 2-D points `(N, 2)` with robust extents: centre, yaw, half."""
    best = None
    for deg in range(0, 90):
        a = math.radians(deg)
        rot = torch.tensor(
            [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=xy.dtype
        )
        loc = xy @ rot  # coordinates along the rotated axes
        lo = torch.quantile(loc, 0.005, dim=0)
        hi = torch.quantile(loc, 0.995, dim=0)
        area = float((hi - lo).prod())
        if best is None or area < best[0]:
            best = (area, a, lo, hi, rot)
    _, a, lo, hi, rot = best
    centre = rot @ ((lo + hi) / 2)
    return centre, a, (hi - lo) / 2


def _circle_fit(xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Algebraic (Kasa) circle fit to `(N, 2)`: centre `(2,)`, radius `()`."""
    a = torch.cat([2 * xy, torch.ones_like(xy[:, :1])], dim=1)
    b = (xy**2).sum(1, keepdim=True)
    sol = torch.linalg.lstsq(a, b).solution[:, 0]
    c = sol[:2]
    return c, torch.sqrt((sol[2] + (c**2).sum()).clamp_min(1e-8))


def _sphere_on_table(p: torch.Tensor, table_height: float, iters: int = 20):
    """Geometric least-squares ball resting on the table: centre ``(x, y, top + r)``, radius.

    Gauss-Newton on the residuals ``|p - c| - r`` with ``c_z = table_height + r``; the
    contact with the table removes the depth-radius ambiguity of a one-sided view.
    """
    x = torch.cat([p[:, :2].mean(0), (p[:, 2].max() - table_height).clamp_min(0.01)[None] / 2])
    for _ in range(iters):
        c = torch.cat([x[:2], (table_height + x[2])[None]])
        d = p - c
        n = d.norm(dim=-1).clamp_min(1e-9)
        res = n - x[2]
        u = d / n[:, None]
        jac = torch.stack([-u[:, 0], -u[:, 1], -u[:, 2] - 1.0], -1)
        step = torch.linalg.lstsq(jac, -res[:, None]).solution[:, 0]
        x = x + step
        x[2] = x[2].clamp_min(0.005)
    return torch.cat([x[:2], (table_height + x[2])[None]]), x[2]


def _circle_geometric(xy: torch.Tensor, iters: int = 20):
    """Geometric least-squares circle `(N, 2)` from the algebraic start: centre, radius."""
    c, r = _circle_fit(xy)
    x = torch.cat([c, r[None]])
    for _ in range(iters):
        d = xy - x[:2]
        n = d.norm(dim=-1).clamp_min(1e-9)
        u = d / n[:, None]
        jac = torch.stack([-u[:, 0], -u[:, 1], -torch.ones_like(n)], -1)
        x = x + torch.linalg.lstsq(jac, -(n - x[2])[:, None]).solution[:, 0]
    return x[:2], x[2].abs()


def fit_parametric(
    kind: str, points: torch.Tensor, normals: torch.Tensor, table_height: float
) -> ParametricShape:
    """Fit a parametric shape of class ``kind`` to one object's stereo points.

    Args:
        kind: ``"box"``, ``"cylinder"``, ``"ball"`` (anything else is fitted as a box).
        points: Points `(N, 3)` (world frame).
        normals: Estimated outward normals `(N, 3)`.
        table_height: Height of the table top the object stands on.

    Returns:
        The shape with batch shape `(1,)`.
    """
    dt = points.dtype
    top_z = torch.quantile(points[:, 2], 0.98)
    height = (top_z - table_height).clamp_min(0.01)
    if kind == "ball":
        c, r = _sphere_on_table(points, table_height)
        return Sphere(c[None], r[None])
    if kind == "cylinder":
        side = normals[:, 2].abs() < 0.5
        xy = points[side, :2] if int(side.sum()) >= 10 else points[:, :2]
        c, r = _circle_geometric(xy)
        centre = torch.cat([c, (table_height + height / 2)[None]])
        return Cylinder(centre[None], r[None], (height / 2)[None], yaw=torch.zeros(1, dtype=dt))
    # Footprint from all points: the top face reaches the far edges, the side faces the near
    # ones (the top face's rim is lost to the normal stencil).
    c, yaw, half = _rect_fit(points[:, :2])
    centre = torch.cat([c, (table_height + height / 2)[None]])
    half = torch.cat([half.clamp_min(0.005), (height / 2)[None]])
    return Box(centre[None], half[None], yaw=torch.tensor([yaw], dtype=dt))


def interior_points(shape: ParametricShape) -> torch.Tensor:
    """Seven interior points `(..., 7, 3)` of a fitted shape.

    Its centre, and the centre moved half-way to the surface along the object's +-x, +-y and
    +-z axes.
    """
    c = shape.center
    if isinstance(shape, Box):
        h = shape.half_extents
    elif isinstance(shape, Cylinder):
        h = torch.stack([shape.radius, shape.radius, shape.half_height], -1)
    else:
        h = shape.radius.unsqueeze(-1).expand(*shape.radius.shape, 3)
    eye = torch.eye(3, dtype=c.dtype)
    offsets = torch.cat([torch.zeros(1, 3, dtype=c.dtype), eye, -eye])  # (7, 3)
    local = 0.5 * offsets * h.unsqueeze(-2)  # (..., 7, 3)
    if shape.yaw is not None:
        cy, sy = torch.cos(shape.yaw), torch.sin(shape.yaw)
        x = cy[..., None] * local[..., 0] - sy[..., None] * local[..., 1]
        y = sy[..., None] * local[..., 0] + cy[..., None] * local[..., 1]
        local = torch.stack([x, y, local[..., 2]], -1)
    return c.unsqueeze(-2) + local


def mirror_completion(
    obs: Observations, shape: ParametricShape, spread: float = 2.0, centre_std: float = 0.005
) -> Observations:
    """The unseen back of an object, guessed by symmetry (after Bohg et al., "Mind the gap").

    Boxes, cans and balls standing on a table look the same after a half turn about the
    vertical axis through their centre, so each seen point, rotated by 180 degrees about the
    fitted shape's axis, is a plausible point of the unseen side; its normal turns with it.
    The guesses get ``spread`` times the original location and normal standard deviations
    plus the fitted centre's uncertainty (``centre_std``, doubled by the rotation), so real
    observations (and touches) overrule them.

    Args:
        obs: Unbatched stereo observations `(N, 3)`.
        shape: The shape fitted to them (batch `(1,)`); only its centre is used.
        spread: Factor on the standard deviations.
        centre_std: Standard deviation of the fitted centre (metres).

    Returns:
        Observations `(N, 3)` of the mirrored points.
    """
    c = shape.center.reshape(3)
    flip = torch.tensor([-1.0, -1.0, 1.0], dtype=c.dtype)
    centre_xy = torch.tensor([1.0, 1.0, 0.0], dtype=c.dtype) * c
    points = (obs.points - centre_xy) * flip + centre_xy
    rot = torch.diag(flip)
    eye = torch.eye(3, dtype=c.dtype)
    cov = spread**2 * (rot @ obs.point_cov @ rot) + (2 * centre_std) ** 2 * eye
    return replace(
        obs,
        points=points,
        point_cov=cov,
        normals=obs.normals * flip,
        normal_noise=spread**2 * obs.normal_noise,
    )


def gp_from_camera(
    obs: list[Observations], interiors: torch.Tensor, values: torch.Tensor | None = None
) -> Posterior:
    """A batched GP `(B,)` from per-environment stereo observations and interior points.

    Args:
        obs: ``B`` unbatched stereo :class:`Observations` (different ``N`` allowed).
        interiors: Interior points `(B, P, 3)`.
        values: Their observed values `(B, P)` (default ``INTERIOR_VALUE``); the episodes use
            ``GP_SLOPE`` times the fitted shape's signed distance, the value the potential's
            slope implies there (a deeper value would bloat the estimate).

    Returns:
        The :class:`~torch_gpis.gp.Posterior` with batch shape `(B,)`.
    """
    stacked = stack(obs)
    kw = stacked.as_kwargs(normal_scale=GP_SLOPE)
    b, p = interiors.shape[:2]
    like = interiors
    kw["points"] = torch.cat([kw["points"], interiors], 1)
    kw["normals"] = torch.cat([kw["normals"], torch.zeros_like(interiors)], 1)
    kw["point_noise"] = torch.cat(
        [kw["point_noise"], torch.full((b, p), 1e-3, dtype=like.dtype)], 1
    )
    eye = torch.eye(3, dtype=like.dtype).expand(b, p, 3, 3)
    kw["normal_noise"] = torch.cat([kw["normal_noise"], eye], 1)
    kw["mask"] = torch.cat([kw["mask"], torch.ones(b, p, dtype=torch.bool)], 1)
    kw["normal_mask"] = torch.cat([kw["normal_mask"], torch.zeros(b, p, dtype=torch.bool)], 1)
    kw["values"] = torch.cat(
        [
            kw["values"],
            torch.full((b, p), INTERIOR_VALUE, dtype=like.dtype) if values is None else values,
        ],
        1,
    )
    gp = GPIS(SquaredExponential(length_scale=GP_LENGTH_SCALE, variance=1.0), prior_mean=1.0)
    points = kw.pop("points")
    normals = kw.pop("normals")
    return gp.condition(points, normals, **kw)
