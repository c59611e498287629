"""Grasp sites: where the three fingertips should go, chosen from a shape estimate alone.

The tip-potential task (:class:`~torch_gpis.control.tasks.TipPotential`) drives every fingertip
to the *nearest* point of the zero level; for a palm above a flat object that is its top face,
and closing then presses the fingers' end faces into the top while the pads stay off. A grasp
site puts the tips *beside* the object instead, across its smallest horizontal extent: the
thumb (``f3``) on one side, the two fingers (``f1``, ``f2``) on the other, at the estimate's
mid-height (clear of the table). :class:`~torch_gpis.control.tasks.TipSite` attracts each tip
to its site while the tip potential keeps it on the surface.

:func:`grasp_sites` reads only the potential it is given (the one the controller is driven on:
for a GP the posterior moved out by the standoff, :class:`~torch_gpis.sim.standoff.
StandoffPotential`; for a fitted shape the inflated fit), a sphere that holds the object and
the current fingertips. Steps, batched over ``B`` estimates:

1. *Inside points.* A ``grid^3`` lattice over the cube around the sphere; the points where the
   potential is negative and above the table. Their horizontal centroid is the grasp's centre,
   the principal axes of their horizontal spread give the minor axis ``a`` (the smallest width)
   and the major axis ``b``.
2. *Height.* Vertical rays from the centroid's vertical (or, where the estimate is not
   inside there, the inside point nearest to it), up and
   down to the zero level, give the top of the driven surface (less ``standoff`` it is the
   object's top; or the caller gives the top, e.g. a camera's highest seen points) and its
   bottom. The sites lie at mid-height between the
   table and that top, raised to ``clearance`` above the table (a fingertip's end face is
   below its tip point when the finger points down), but never above the top less 5 mm nor
   below the driven bottom plus 2 mm (an estimate that ends above the table).
3. *Sites.* From the centre at that height, rays along ``+a`` and ``-a`` find the zero level
   (bisection): the thumb's site on the side the thumb already faces (the least turn of the
   hand), the fingers' sites on the other side (rays from the grasp centre at that height,
   the inside point's vertical), ``spacing / 2`` to either side along ``b``
   (shrunk on an object narrower than that) with ``f1`` on the side it faces.

A member whose centre is not inside its estimate, or whose rays find no zero level, is marked
invalid (the caller then keeps the plain reach).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from torch_gpis._validation import check_floating
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.potential import Potential

__all__ = ["GraspSites", "grasp_sites", "ray_to_surface"]


@dataclass
class GraspSites:
    """Fingertip sites of ``B`` estimates.

    Attributes:
        sites: Site points `(B, 3, 3)` for the tips ``f1``, ``f2``, ``f3`` (thumb), on the zero
            level of the potential.
        outward: Unit outward directions `(B, 3, 3)` at the sites (horizontal, ``-a`` for the
            fingers and ``+a`` for the thumb, ``a`` pointing from the fingers to the thumb).
        valid: `(B,)` bool.
        center: Grasp centres `(B, 3)` (on the inside point's vertical, at the site height).
        axis: Minor horizontal axes `(B, 3)`, pointing from the fingers' side to the thumb's.
        top: Estimated object tops `(B,)` (world z, the driven top less ``standoff``).
        length: Extents `(B,)` of the estimates along their major horizontal axis through the
            grasp centre (the driven extent less twice ``standoff``).
    """

    sites: torch.Tensor
    outward: torch.Tensor
    valid: torch.Tensor
    center: torch.Tensor
    axis: torch.Tensor
    top: torch.Tensor
    length: torch.Tensor


def ray_to_surface(
    potential: Potential,
    start: torch.Tensor,
    direction: torch.Tensor,
    length: torch.Tensor,
    samples: int = 48,
    iterations: int = 30,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The first zero crossing of the potential along rays from inside points.

    Args:
        potential: Batch `(B,)`.
        start: Ray origins `(B, R, 3)` (where the potential should be negative).
        direction: Unit directions `(B, R, 3)`.
        length: Longest travel `(B,)` (metres).
        samples: Even samples along a ray that bracket the crossing.
        iterations: Bisection steps within the bracket.

    Returns:
        Distances `(B, R)` to the first crossing and `(B, R)` bool, True where the start is
        inside and a crossing was found.
    """
    n_b, n_r, _ = start.shape
    t = torch.linspace(0.0, 1.0, samples + 1, dtype=start.dtype, device=start.device)
    t = t[None, None, :] * length[:, None, None]  # (B, 1, S+1)
    pts = start[:, :, None] + t[..., None] * direction[:, :, None]  # (B, R, S+1, 3)
    f = potential.mean(pts.reshape(n_b, -1, 3)).reshape(n_b, n_r, samples + 1)
    out = f >= 0
    found = out.any(-1) & (f[..., 0] < 0)
    k = torch.where(
        found, out.to(torch.int64).argmax(-1), torch.ones_like(f[..., 0], dtype=torch.int64)
    )
    k = k.clamp_min(1)
    tt = t.expand(n_b, n_r, -1)
    lo = tt.gather(-1, (k - 1)[..., None])[..., 0]
    hi = tt.gather(-1, k[..., None])[..., 0]
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        fm = potential.mean(start + mid[..., None] * direction)
        inside = fm < 0
        lo = torch.where(inside, mid, lo)
        hi = torch.where(inside, hi, mid)
    return 0.5 * (lo + hi), found


def grasp_sites(
    potential: Potential,
    center: torch.Tensor,
    radius: torch.Tensor,
    tips: torch.Tensor,
    table_height: float,
    standoff: torch.Tensor,
    clearance: float = 0.025,
    spacing: float = 0.05,
    grid: int = 20,
    top: torch.Tensor | None = None,
    depth: float | None = None,
) -> GraspSites:
    """Fingertip sites beside the estimate, across its smallest horizontal extent.

    Args:
        potential: The potential the reach is driven on, batch `(B,)` (negative inside).
        center: Centres `(B, 3)` of spheres holding the object.
        radius: Their radii `(B,)` (the driven surface may lie up to ``standoff`` beyond).
        tips: Current fingertips `(B, 3, 3)` (``f1``, ``f2``, ``f3``): they pick the thumb's
            side and which finger goes where.
        table_height: The table plane (world z).
        standoff: How far the potential's zero level lies off the object `(B,)` (metres).
        clearance: Lowest site height above the table (metres).
        spacing: Distance of the two fingers' sites along the major axis (metres).
        grid: Lattice points per axis of the inside-point search.
        top: Optional object tops `(B,)` (world z) known otherwise (e.g. a camera's highest
            seen points), used instead of the vertical ray's (a one-view GP's zero level can
            bulge centimetres above a flat object).
        depth: Optional largest depth of the sites below the top (metres): a tall object's
            sites then sit near its top rather than at mid-height, where a hand coming from
            above reaches them.

    Returns:
        :class:`GraspSites`.
    """
    check_floating("center", center)
    n_b = center.shape[0]
    if center.shape != (n_b, 3) or radius.shape != (n_b,) or standoff.shape != (n_b,):
        raise ShapeError("`center` must be (B, 3), `radius` and `standoff` (B,)")
    if tips.shape != (n_b, 3, 3):
        raise ShapeError(f"`tips` must have shape (B, 3, 3), got {tuple(tips.shape)}")
    if grid < 4 or not clearance >= 0 or not spacing >= 0:
        raise InputDataError("`grid` must be >= 4, `clearance` and `spacing` >= 0")
    if depth is not None and not depth > 0:
        raise InputDataError(f"`depth` must be > 0 or None, got {depth!r}")
    dt, dev = center.dtype, center.device
    reach = radius + standoff.clamp_min(0.0)  # (B,)
    # 1. Inside points on a lattice over the cube around the sphere.
    u = torch.linspace(-1.0, 1.0, grid, dtype=dt, device=dev)
    lat = torch.stack(torch.meshgrid(u, u, u, indexing="ij"), -1).reshape(-1, 3)
    pts = center[:, None] + reach[:, None, None] * lat[None]  # (B, G, 3)
    inside = (potential.mean(pts) < 0) & (pts[..., 2] > table_height)
    w = inside.to(dt)
    count = w.sum(-1)
    xy = pts[..., :2]
    mean = (w[..., None] * xy).sum(1) / count.clamp_min(1.0)[:, None]
    d = (xy - mean[:, None]) * w[..., None]
    cov = d.mT @ d / count.clamp_min(1.0)[:, None, None]  # (B, 2, 2)
    _, vec = torch.linalg.eigh(cov + 1e-12 * torch.eye(2, dtype=dt, device=dev))
    zero = torch.zeros(n_b, 1, dtype=dt, device=dev)
    a = torch.cat([vec[:, :, 0], zero], -1)  # minor axis (smallest eigenvalue first)
    b = torch.cat([vec[:, :, 1], zero], -1)
    # 2. Height: from the inside point nearest the centroid's vertical, rays up and down to
    # the zero level; the top less the standoff is the object's.
    gap = ((xy - mean[:, None]) ** 2).sum(-1) + torch.where(inside, 0.0, torch.inf)
    start = pts.gather(1, gap.argmin(-1)[:, None, None].expand(-1, 1, 3))  # (B, 1, 3)
    on_axis = torch.cat([mean[:, None], start[..., 2:]], -1)  # the centroid's own vertical
    start = torch.where((potential.mean(on_axis) < 0)[..., None], on_axis, start)
    up = torch.zeros(n_b, 2, 3, dtype=dt, device=dev)
    up[:, 0, 2], up[:, 1, 2] = 1.0, -1.0
    run, ok_z = ray_to_surface(potential, start.expand(-1, 2, -1), up, 2.0 * reach)
    if top is None:
        top = start[:, 0, 2] + run[:, 0] - standoff
    elif top.shape != (n_b,):
        raise ShapeError(f"`top` must have shape (B,) = ({n_b},), got {tuple(top.shape)}")
    bottom = start[:, 0, 2] - run[:, 1]  # where the estimate ends below (the table, or above)
    mid = 0.5 * (table_height + top)
    h = torch.maximum(mid, torch.minimum(torch.full_like(mid, table_height + clearance),
                                         top - 0.005))  # fmt: skip
    if depth is not None:
        h = torch.maximum(h, top - depth)
    h = torch.maximum(h, bottom + 0.002)
    c = torch.cat([start[:, 0, :2], h[:, None]], -1)  # (B, 3)
    # 3. The thumb on the side it faces now; f1 on the side it faces along b.
    thumb_side = ((tips[:, 2] - tips[:, :2].mean(1)) * a).sum(-1)
    a = torch.where((thumb_side < 0)[:, None], -a, a)
    b = torch.where((((tips[:, 0] - tips[:, 1]) * b).sum(-1) < 0)[:, None], -b, b)
    # Half widths along +-b bound the fingers' offset.
    dirs = torch.stack([b, -b], 1)
    wb, ok_b = ray_to_surface(potential, c[:, None].expand(-1, 2, -1), dirs, 2.0 * reach)
    half_b = (wb.amin(-1) - standoff).clamp_min(0.0)
    off = torch.minimum(torch.full_like(half_b, 0.5 * spacing), 0.6 * half_b)
    starts = torch.stack([c + off[:, None] * b, c - off[:, None] * b, c], 1)  # f1, f2, thumb
    out = torch.stack([-a, -a, a], 1)
    dist, ok = ray_to_surface(potential, starts, out, 2.0 * reach)
    sites = starts + dist[..., None] * out
    valid = ok.all(-1) & ok_z.all(-1) & ok_b.all(-1) & (count >= 8)
    length = (wb.sum(-1) - 2.0 * standoff).clamp_min(0.0)
    return GraspSites(sites, out, valid, c, a, top, length)
