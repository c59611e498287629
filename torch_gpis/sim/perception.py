"""The ``parametric`` baseline's shape fits, and the names of the shape sources.

Three sources, as in the grasp episodes:

* ``parametric``: the paper's Sec. IV-B pipeline and this project's baseline. It is told the
  object's *true class* (the paper's colour segmentation "delivers a contour which fits one of
  the predefined shapes"); a mesh object is fitted as a box. Pose and size are fitted to the
  stereo points and a parametric ISP (:mod:`torch_gpis.shapes`) is built. Box: yaw and
  footprint from the minimum-area rectangle (robust 2-98 % extents) of the points, height from
  the top above the table. Cylinder: geometric circle fit to the side points' x-y, height from
  the top. Ball: geometric sphere fit resting on the table. Objects stand on the table, so the
  centre height is half the height.
* ``camera``: a class-free GP from the same view (:mod:`torch_gpis.sim.camera_gp`); it never
  reads the class, pose, size or mesh.
* ``camera+touch``: that GP updated online (:meth:`Posterior.update`) with the pads' contacts
  (:mod:`torch_gpis.sim.tactile`'s pad model) during the reach and the closing.
* ``camera+explore``: ``camera+touch`` after an exploration: before the reach, one fingertip
  touches the estimate where it is least sure
  (:func:`~torch_gpis.control.touch_targets.touch_targets`), ``EpisodeConfig.touches`` times.
"""

from __future__ import annotations

import math

import torch

from torch_gpis.shapes import Box, Cylinder, ParametricShape, Sphere

SHAPE_SOURCES = ("parametric", "camera", "camera+touch", "camera+explore")
#: The sources whose GP takes the pads' contacts online.
TOUCH_SOURCES = ("camera+touch", "camera+explore")


def _rect_fit(xy: torch.Tensor) -> tuple[torch.Tensor, float, torch.Tensor]:
    """Minimum-area rectangle of 2-D points `(N, 2)` with robust extents: centre, yaw, half."""
    best = None
    angles = [math.radians(deg) for deg in range(0, 90)]
    rots = torch.tensor(
        [[[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]] for a in angles],
        dtype=xy.dtype,
        device=xy.device,
    )  # (90, 2, 2): one copy to the points' device
    for a, rot in zip(angles, rots, strict=True):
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
        yaw = torch.zeros(1, dtype=dt, device=points.device)
        return Cylinder(centre[None], r[None], (height / 2)[None], yaw=yaw)
    # Footprint from all points: the top face reaches the far edges, the side faces the near
    # ones (the top face's rim is lost to the normal stencil).
    c, yaw, half = _rect_fit(points[:, :2])
    centre = torch.cat([c, (table_height + height / 2)[None]])
    half = torch.cat([half.clamp_min(0.005), (height / 2)[None]])
    return Box(centre[None], half[None], yaw=torch.tensor([yaw], dtype=dt, device=points.device))
