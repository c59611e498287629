"""A class-free GP shape estimate from one stereo view, the table and the free space the camera saw.

What the estimate uses is what a robot has: the stereo points of the object's pixels (the
object-versus-table segmentation, as the paper's colour segmentation), the depth image, the
camera's pose and the table plane. It never reads the object's class, pose, size or mesh.

Steps (:func:`camera_estimate`):

1. **Points by a rule.** All object pixels are triangulated; the finest voxel grid (from
   ``voxel`` up by 25 % steps) whose one-point-per-voxel subsample fits ``max_points`` keeps
   the points evenly spread over the seen surface (a dense GP with gradients costs
   ``(4 N)^3 / 3``; ``max_points`` is that budget).
2. **Centre and size** from the points in the camera's horizontal frame (``u`` along the view,
   ``v`` across it): ``v`` from the silhouette's robust extent, ``u`` from the seen range,
   pushed back to at least half the silhouette's width behind the front (one view sees only
   the front half of a round object); the height from the top of the points to the table.
3. **Symmetric completion** of the unseen back (:func:`mirror_completion`, after Bohg et al.,
   "Mind the gap"): the seen points turned by 180 degrees about the vertical axis through the
   centre, with inflated noise, so touches and real points overrule them. A mirrored point
   where the depth image saw through (:func:`seen_free`: a thin object seen end-on, its
   centre pushed back, is mirrored onto visible table) is dropped.
4. **Hyperparameters** from the library's estimator (:func:`torch_gpis.gp.estimator.
   estimate_shape`: marginal likelihood, the one slope rule ``normal_scale = mean_slope(3)
   sqrt(s2) / l``) on the completed points, with the stereo noise given (fitted, a one-sided
   view's noise absorbs the missing back).
5. **Prior mean**: the bounded ellipsoid (:func:`torch_gpis.gp.prior_mean.fit_ellipsoid`) of
   the completed points and their footprint (the upward-facing points dropped onto the
   table: the object rests there, and the ellipsoid of a flat object's top alone is a thin
   sheet that leaves the estimate hollow), with the unit-slope distance (its slope is the
   normals' slope across every axis: the radial form is several times too steep across a flat
   object, and the GP then rings into a phantom lobe above it), so the unseen back is neither
   hollow nor unbounded.
6. **Free space** as positive value observations (``f = tanh(normal_scale * distance)``, the
   distance to the nearest seen or mirrored point, an upper bound of the distance to the
   surface, in the prior's bounded form, with 30 % noise): points 1.5, 4 and 8 cm in front of
   the seen points along their camera rays (``RAY_OFFSETS``);
   points along the rays just past the silhouette (pixels that saw the table behind the
   object) at the object's depths (only those within ``FREE_RANGE`` of the seen points are
   kept); and a grid 1 cm below the table plane, valued at that 1 cm (the object rests on the
   table: under its footprint the unseen bottom is that close); and the space around the
   object the camera saw through (:func:`seen_free`), on a grid 0.75 cm apart within 4 cm of
   the seen and mirrored points (``CARVE_*``): without it the GP rings into lobes several
   centimetres wide beside a long, thin object, where neither of the ray rules reaches. Such
   a point's distance is also at most its distance to the nearest place the object may be
   (:func:`maybe_object`: hidden from the camera, or seen on the object): near the unseen
   lower half of a round object the nearest seen point is much further than the surface.

The result is a :class:`CameraEstimate`; batching pads the observations of ``B`` views into
one posterior with per-member hyperparameters (:func:`batch_estimates`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch

from torch_gpis.gp.estimator import estimate_shape, mean_slope
from torch_gpis.gp.free_space import free_space_noise, free_space_values, nearest_distance
from torch_gpis.gp.gpis import GPIS, Posterior
from torch_gpis.gp.kernels import SquaredExponential
from torch_gpis.gp.local import LocalGPIS
from torch_gpis.gp.prior_mean import fit_ellipsoid
from torch_gpis.sensing import Observations, fuse
from torch_gpis.sim.camera import CameraConfig, Frame

#: Free points further than this from every seen point are dropped (metres).
FREE_RANGE = 0.09
#: Free points along every seen point's camera ray, this far in front of it (metres), and the
#: stride through the seen points at each offset. The near ones pin the slope off the seen
#: surface; the far ones keep the posterior from ringing into a phantom lobe above a flat
#: face (the GP's extrapolation of a face's value and gradient residuals, 2-8 cm out, where no
#: observation bounds it).
RAY_OFFSETS = ((0.015, 1), (0.04, 2), (0.08, 3))
#: Depth of the free-space grid under the table (metres).
TABLE_DEPTH = 0.01
#: Free space the depth image shows (:func:`seen_free`): candidate points on a grid of this step
#: (metres) over the box of the seen and mirrored points, widened by ``CARVE_PAD`` on every
#: side, from ``CARVE_LOW`` above the table to ``CARVE_PAD`` above the top; those the camera
#: saw through are kept, at most ``CARVE_POINTS`` (the voxel rule). Beside a long, thin object
#: the GP otherwise rings into lobes several centimetres wide on the table, where neither the
#: near-ray nor the silhouette points reach.
CARVE_STEP = 0.0075
CARVE_PAD = 0.04
CARVE_LOW = 0.005
CARVE_POINTS = 400
#: A point is seen free when the depth image, at its pixel and the 8 around it, sees at least
#: this much (metres) beyond it: the stereo depth error at the table is a few millimetres.
CARVE_MARGIN = 0.01
#: Points whose normal's vertical component exceeds this face up (the prior's footprint).
UP_NORMAL = 0.5
#: Observation rows (one per point, three more per normal) of a member up to which the camera
#: GP is one dense posterior; beyond it the rows go through LocalGPIS (local experts,
#: docs/model.md). 6000 rows are a 0.3 GB float64 factor and ~5 s of one core per member.
DENSE_ROWS = 6000


@dataclass
class CameraEstimate:
    """One view's class-free shape estimate.

    Attributes:
        kwargs: Observation keywords for ``GPIS.condition`` (points `(N, 3)`, ...), unbatched.
        prior_points: Points `(P, 3)` the ellipsoid prior mean is fitted to.
        length_scale, variance, normal_scale: Fitted hyperparameters (floats; metres, f units,
            1 / metres).
        center: Estimated centre `(3,)` (the approach point).
        half_extent: Estimated half size `(3,)`: along the view, across it, vertical.
        top: Height of the object's top (world z).
        radius: Radius of the sphere about ``center`` that holds every seen and mirrored
            point and the footprint on the table (metres).
        n_points: Real stereo points used (after the voxel rule).
    """

    kwargs: dict
    prior_points: torch.Tensor
    length_scale: float
    variance: float
    normal_scale: float
    center: torch.Tensor
    half_extent: torch.Tensor
    top: float
    radius: float
    n_points: int


def voxel_subsample(points: torch.Tensor, max_points: int, voxel: float = 0.002) -> torch.Tensor:
    """Indices of one point per voxel on the finest grid that keeps at most ``max_points``.

    Args:
        points: Points `(N, 3)`.
        max_points: Budget.
        voxel: Finest voxel edge (metres); grown by 25 % until the budget fits.

    Returns:
        Sorted indices `(K,)`, ``K <= max_points`` (the first point of each voxel).
    """
    n = points.shape[0]
    index = {"dtype": torch.int64, "device": points.device}
    if n <= max_points:
        return torch.arange(n, **index)
    while True:
        keys = torch.floor(points / voxel).to(torch.int64)
        _, inv = torch.unique(keys, dim=0, return_inverse=True)
        first = torch.full((int(inv.max()) + 1,), n, **index)
        first = first.scatter_reduce(0, inv, torch.arange(n, **index), reduce="amin")
        if first.numel() <= max_points:
            return first.sort().values
        voxel *= 1.25


def view_frame(eye: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Rows ``u`` (horizontal view direction), ``v`` (across), ``z`` `(3, 3)`."""
    d = points.mean(0) - eye
    u = torch.stack([d[0], d[1], torch.zeros_like(d[0])])
    u = u / u.norm()
    v = torch.stack([-u[1], u[0], torch.zeros_like(u[0])])
    z = torch.tensor([0.0, 0.0, 1.0], dtype=points.dtype, device=points.device)
    return torch.stack([u, v, z])


def centre_and_size(
    points: torch.Tensor, eye: torch.Tensor, table_height: float, rim: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Class-free centre `(3,)`, half extents `(3,)` (u, v, z) and top height of one view.

    ``rim`` (metres) is how far the points stop short of the silhouette.
    """
    rot = view_frame(eye, points)
    loc = points @ rot.T
    lo = torch.quantile(loc, 0.005, dim=0)
    hi = torch.quantile(loc, 0.995, dim=0)
    top = float(torch.quantile(points[:, 2], 0.99))
    # The points stop ``rim`` short of the silhouette (the normals' pixel stencil).
    half_v = (hi[1] - lo[1]) / 2 + rim
    # One view sees a round object's front half only: its centre lies at least half its
    # width behind the front.
    cu = torch.maximum((lo[0] + hi[0]) / 2, lo[0] + half_v)
    half_u = torch.maximum(cu - lo[0], (hi[0] - lo[0]) / 2)
    cv = (lo[1] + hi[1]) / 2
    h = max(top - table_height, 0.01) / 2
    c = cu * rot[0] + cv * rot[1]
    opts = {"dtype": points.dtype, "device": points.device}
    c = torch.stack([c[0], c[1], torch.tensor(table_height + h, **opts)])
    return c, torch.stack([half_u, half_v, torch.tensor(h, **opts)]), top


def mirror_completion(
    obs: Observations, center: torch.Tensor, spread: float = 2.0, centre_std: float = 0.005
) -> Observations:
    """The unseen back guessed by symmetry: seen points turned 180 degrees about a vertical axis.

    Args:
        obs: Unbatched stereo observations `(N, 3)`.
        center: A point `(3,)` on the axis (only x and y are used).
        spread: Factor on the location and normal standard deviations of the guesses.
        centre_std: Standard deviation of the centre (metres), doubled by the rotation.

    Returns:
        Observations `(N, 3)` of the mirrored points.
    """
    c = center.reshape(3)
    opts = {"dtype": c.dtype, "device": c.device}
    flip = torch.tensor([-1.0, -1.0, 1.0], **opts)
    centre_xy = torch.tensor([1.0, 1.0, 0.0], **opts) * c
    points = (obs.points - centre_xy) * flip + centre_xy
    rot = torch.diag(flip)
    eye = torch.eye(3, **opts)
    cov = spread**2 * (rot @ obs.point_cov @ rot) + (2 * centre_std) ** 2 * eye
    return replace(
        obs,
        points=points,
        point_cov=cov,
        normals=obs.normals * flip,
        normal_noise=spread**2 * obs.normal_noise,
    )


def _look_up(points: torch.Tensor, frame: Frame, camera: CameraConfig):
    """What the image saw at points `(N, 3)`, each `(N,)`.

    In view, the point's depth, the nearest depth seen at its pixel and the 8 around it, and
    its pixel's segmentation label.
    """
    h, w = frame.depth.shape
    cam = camera.stereo_camera(points.dtype, points.device)
    p = cam.to_camera(points)
    z = p[:, 2]
    ahead = z > camera.near
    zs = torch.where(ahead, z, torch.ones_like(z))
    col = torch.floor(camera.focal_length * p[:, 0] / zs + w / 2).to(torch.int64)
    row = torch.floor(camera.focal_length * p[:, 1] / zs + h / 2).to(torch.int64)
    ok = ahead & (col >= 1) & (col < w - 1) & (row >= 1) & (row < h - 1)
    # the nearest depth of each 3 x 3 neighbourhood: a point beside a silhouette edge is free
    # only when no pixel around its own saw something in front of it
    d = np.pad(frame.depth, 1, mode="edge")
    near = np.min([d[i : i + h, j : j + w] for i in range(3) for j in range(3)], axis=0)
    r, c = row.clamp(0, h - 1), col.clamp(0, w - 1)
    seen = torch.as_tensor(near, dtype=points.dtype, device=points.device)[r, c]
    label = torch.as_tensor(frame.segmentation, device=points.device)[r, c]
    return ok, z, seen, label


def seen_free(
    points: torch.Tensor, frame: Frame, camera: CameraConfig, margin: float = CARVE_MARGIN
) -> torch.Tensor:
    """Which points `(N, 3)` the camera saw through, `(N,)` bool.

    A point is free space when the depth image, at the pixel it projects to and the 8 around
    it, reads at least ``margin`` beyond the point's own depth: the ray to whatever the camera
    saw there (table, object or nothing) passed through it. Points outside the image or behind
    the camera are not seen free.
    """
    return _free(_look_up(points, frame, camera), margin)


def maybe_object(
    points: torch.Tensor,
    frame: Frame,
    body: int,
    camera: CameraConfig,
    margin: float = CARVE_MARGIN,
) -> torch.Tensor:
    """Which points `(N, 3)` may be the object's, `(N,)` bool.

    Those hidden (the image saw something in front of them, or they are out of view) and those
    within ``margin`` of the depth of a pixel of ``body``. A point just over the seen table is
    neither seen free nor the object's.
    """
    return _maybe(_look_up(points, frame, camera), body, margin)


def _free(look, margin: float = CARVE_MARGIN) -> torch.Tensor:
    ok, z, seen, _ = look
    return ok & (seen > z + margin)


def _maybe(look, body: int, margin: float = CARVE_MARGIN) -> torch.Tensor:
    ok, z, seen, label = look
    return ~ok | (seen < z - margin) | ((seen - z).abs() <= margin) & (label == body)


def _select(obs: Observations, keep: torch.Tensor) -> Observations:
    return Observations(**{k: getattr(obs, k)[keep] for k in obs.__dataclass_fields__})


def _carve_candidates(points: torch.Tensor, table_height: float, top: float) -> torch.Tensor:
    """Grid points `(M, 3)` over the box of ``points`` (see :data:`CARVE_STEP`)."""
    opts = {"dtype": points.dtype, "device": points.device}
    lo, hi = points[:, :2].min(0).values - CARVE_PAD, points[:, :2].max(0).values + CARVE_PAD
    axes = [torch.arange(float(lo[k]), float(hi[k]) + 1e-9, CARVE_STEP, **opts) for k in (0, 1)]
    axes.append(torch.arange(table_height + CARVE_LOW, top + CARVE_PAD + 1e-9, CARVE_STEP, **opts))
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def _with_footprint(obs: Observations, table_height: float) -> torch.Tensor:
    """The points `(N + K, 3)` and the ``K`` upward-facing ones dropped onto the table.

    The object rests on the table: the ellipsoid prior fitted to the points a view sees
    (mostly on the top) is a thin sheet under the top of a flat object, and the estimate comes
    out hollow between the top and the table. Dropped points make it span the height.
    """
    up = obs.normals[:, 2] > UP_NORMAL
    low = obs.points[up].clone()
    low[:, 2] = table_height
    return torch.cat([obs.points, low])


def free_space(points: torch.Tensor, values: torch.Tensor) -> Observations:
    """Value observations `(K, 3)` of free space: ``f = values``.

    The noise is :func:`~torch_gpis.gp.free_space.free_space_noise`'s (relative, 30 %).
    """
    k = points.shape[0]
    opts = {"dtype": points.dtype, "device": points.device}
    z = torch.zeros(k, 3, **opts)
    up = z.clone()
    up[:, 2] = 1.0
    return Observations(
        points=points,
        point_cov=torch.zeros(k, 3, 3, **opts),
        point_noise=free_space_noise(values),
        normals=up,
        normal_noise=torch.eye(3, **opts).expand(k, 3, 3).clone(),
        mask=torch.ones(k, dtype=torch.bool, device=points.device),
        normal_mask=torch.zeros(k, dtype=torch.bool, device=points.device),
        values=values,
    )


def _silhouette_rays(frame, body, cfg: CameraConfig, table_height, depths, stride=3, device=None):
    """Free points (on ``device``) along the rays of the pixels just outside the silhouette."""
    mask = frame.segmentation == body
    h, w = mask.shape
    grown, rings = mask.copy(), []
    for _ in range(4):
        nxt = grown.copy()
        nxt[1:] |= grown[:-1]
        nxt[:-1] |= grown[1:]
        nxt[:, 1:] |= grown[:, :-1]
        nxt[:, :-1] |= grown[:, 1:]
        rings.append(nxt & ~grown)
        grown = nxt
    cam = cfg.stereo_camera(device=device)
    f64 = {"dtype": torch.float64, "device": device}
    pts = []
    for ring in rings:
        ii, jj = np.nonzero(ring)
        ii, jj = ii[::stride], jj[::stride]
        if ii.size == 0:
            continue
        uv = torch.tensor(np.stack([jj + 0.5 - w / 2, ii + 0.5 - h / 2], -1), **f64)
        seen = torch.tensor(frame.depth[ii, jj], **f64)
        for z in depths:
            zz = torch.full_like(seen, float(z))
            p = cam.triangulate(uv[None], (cfg.focal_length * cfg.baseline / zz)[None])[0]
            ok = (p[:, 2] > table_height + 0.004) & (zz < seen - 0.005)
            pts.append(p[ok])
    if not pts:
        return torch.zeros(0, 3, **f64)
    return torch.cat(pts)


def camera_estimate(
    obs: Observations,
    frame: Frame,
    body: int,
    camera: CameraConfig,
    table_height: float,
    max_points: int = 300,
    normal_std: float = 0.3,
    fit_points: int = 64,
    carve: bool = True,
    footprint: bool = True,
) -> CameraEstimate:
    """The class-free estimate of one view (see the module docs).

    Args:
        obs: Stereo observations `(N, 3)` of all the object's pixels.
        frame: The rendered frame (depth and segmentation).
        body: The segmentation label of the object's pixels.
        camera: The camera that rendered it.
        table_height: Height of the table plane.
        max_points: Budget of real stereo points (the voxel rule picks them).
        normal_std: Noise per component of the depth-image normals.
        fit_points: Observations the hyperparameter fit uses (voxel rule again).
        carve: Use the space the camera saw through (:func:`seen_free`): drop mirrored points
            there and add free points around the object (steps 3 and 6).
        footprint: Fit the prior to the points and their footprint on the table (step 5).
            Both are on by default; off, they measure what they add
            (``scripts/camera_similarity.py``).

    Returns:
        A :class:`CameraEstimate`.
    """
    dt, dev = obs.points.dtype, obs.points.device
    opts = {"dtype": dt, "device": dev}
    idx = voxel_subsample(obs.points, max_points)
    sub = _select(obs, idx)
    eye = torch.tensor(camera.eye, **opts)
    # object_points keeps pixels whose +-2 pixel normal stencil lies on the object
    rim = 2.0 * float((obs.points - eye).norm(dim=-1).mean()) / camera.focal_length
    center, half, top = centre_and_size(obs.points, eye, table_height, rim)
    back = mirror_completion(sub, center)
    # A guess where the camera saw through (the table or the object beyond it) is wrong: a
    # thin object seen end-on, with its centre pushed back, would be mirrored onto the table.
    if carve:
        back = _select(back, ~seen_free(back.points, frame, camera))
    both = fuse(sub, back)
    # Stereo noise as given: the RMS location std of the real points.
    point_std = float(sub.point_cov.diagonal(dim1=-2, dim2=-1).sum(-1).mean().div(3).sqrt())
    # The likelihood needs only an even subset (the estimator fits on 48 observations anyway);
    # its own posterior on the subset is discarded.
    pick = voxel_subsample(both.points, fit_points)
    fit = estimate_shape(both.points[pick], both.normals[pick], point_std=point_std,
                         normal_std=normal_std, fit_points=fit_points)  # fmt: skip
    # One view leaves the length scale unidentified: the likelihood runs to its upper bound
    # (five RMS radii; observed on the box, can, ball and dev-set meshes), a nearly flat
    # potential. Capped at the object's estimated half size, as the estimator caps it without
    # normals; the slope follows from the capped value by the library's one rule.
    ls = min(float(fit.length_scale), float(half.max()))
    var = float(fit.variance)
    c = mean_slope(3) * math.sqrt(var) / ls
    # Free space in front of the seen points, along their rays.
    ray = sub.points - eye
    ray = ray / ray.norm(dim=-1, keepdim=True)
    fp = [sub.points[::stride] - off * ray[::stride] for off, stride in RAY_OFFSETS]
    # Past the silhouette, at the object's depths along the optical axis.
    fwd = torch.tensor(camera.target, **opts) - eye
    fwd = fwd / fwd.norm()
    depth = (obs.points - eye) @ fwd
    d0, d1 = float(depth.min()), float(depth.max()) + 2 * float(half[0])
    fp.append(_silhouette_rays(frame, body, camera, table_height, np.linspace(d0, d1, 3),
                               stride=6, device=dev))  # fmt: skip
    bound = [torch.full((p.shape[0],), math.inf, **opts) for p in fp]
    if carve:  # around the object, the space the camera saw through
        cand = _carve_candidates(both.points, table_height, top)
        look = _look_up(cand, frame, camera)  # one projection for both questions below
        free_c = _free(look)
        # blocks of 32768 rows: the carving grid of a large object has 10^5 points
        near = nearest_distance(cand, both.points, block=32768)
        carved = cand[free_c & (near > CARVE_STEP) & (near < CARVE_PAD)]
        carved = carved[voxel_subsample(carved, CARVE_POINTS, voxel=CARVE_STEP)]
        # The object lies where it may be (hidden or seen), so a carved point is at least as
        # far from its surface as from the nearest such place: below the bound above.
        blocked = torch.cat([cand[_maybe(look, body)], both.points])
        bound.append(nearest_distance(carved, blocked, block=32768))
        fp.append(carved)
    fp = torch.cat(fp)
    # A free point's distance to the surface is at most its distance to the nearest seen (or
    # mirrored) point; that distance is the value's estimate, in the bounded form of the prior
    # mean (``tanh(c d)``: ``c d`` near the surface, the bias 1 far away). Points further than
    # FREE_RANGE say nothing the prior mean does not say.
    dist = torch.minimum(torch.cdist(fp, both.points).min(-1).values, torch.cat(bound))
    keep = dist < FREE_RANGE
    fp, fv = fp[keep], free_space_values(dist[keep], c)
    # Nothing below the table: a grid TABLE_DEPTH under it around the footprint. The object
    # rests on the table, so under the footprint its unseen bottom is TABLE_DEPTH away (the
    # nearest seen point, on the top, would claim the object's height).
    r = float(half[:2].max()) + 0.02
    g = torch.linspace(-r, r, 5, **opts)
    gx, gy = torch.meshgrid(g, g, indexing="ij")
    below = torch.stack([gx.flatten() + center[0], gy.flatten() + center[1],
                         torch.full((25,), table_height - TABLE_DEPTH, **opts)], -1)  # fmt: skip
    fp = torch.cat([fp, below])
    fv = torch.cat([fv, torch.full((25,), math.tanh(c * TABLE_DEPTH), **opts)])
    free = free_space(fp, fv)
    kwargs = fuse(both, free).as_kwargs(normal_scale=c)
    return CameraEstimate(
        kwargs=kwargs,
        prior_points=_with_footprint(both, table_height) if footprint else both.points,
        length_scale=ls,
        variance=var,
        normal_scale=c,
        center=center,
        half_extent=half,
        top=top,
        radius=max(
            float((both.points - center).norm(dim=-1).max()),
            float(torch.linalg.vector_norm(torch.stack([half[0], half[1], half[2]]))),
        ),
        n_points=int(idx.numel()),
    )


def _pad(t: torch.Tensor, n: int, fill) -> torch.Tensor:
    pad = torch.full((n - t.shape[0],) + t.shape[1:], fill, dtype=t.dtype, device=t.device)
    return torch.cat([t, pad])


def camera_gp(kernel: SquaredExponential, prior, mask: torch.Tensor, normal_mask: torch.Tensor):
    """The GP the observations go through: dense up to :data:`DENSE_ROWS` rows, else local.

    ``mask`` and ``normal_mask`` `(B, N)` mark the real points and normals; the largest
    member's row count decides.
    """
    rows = int((mask.sum(-1) + 3 * (normal_mask & mask).sum(-1)).max())
    if rows <= DENSE_ROWS:
        return GPIS(kernel, prior_mean=prior)
    return LocalGPIS(kernel, prior_mean=prior)


def batch_estimates(estimates: list[CameraEstimate]) -> Posterior:
    """One posterior `(B,)` from ``B`` estimates: padded observations, per-member hyperparameters.

    Each member keeps its own length scale, variance, slope and ellipsoid prior mean.
    """
    dt = estimates[0].prior_points.dtype
    opts = {"dtype": dt, "device": estimates[0].prior_points.device}
    n = max(e.kwargs["points"].shape[0] for e in estimates)
    m = max(e.prior_points.shape[0] for e in estimates)
    kw: dict = {}
    fills = {"points": 0.0, "normals": 1 / math.sqrt(3), "point_noise": 1.0, "normal_noise": 0.0,
             "mask": False, "normal_mask": False, "values": 0.0}  # fmt: skip
    for k, fill in fills.items():
        kw[k] = torch.stack([_pad(e.kwargs[k], n, fill) for e in estimates])
    eye = torch.eye(3, **opts)
    pad_rows = ~kw["mask"]
    kw["normal_noise"] = torch.where(pad_rows[..., None, None], eye, kw["normal_noise"])
    ls = torch.tensor([e.length_scale for e in estimates], **opts)
    s2 = torch.tensor([e.variance for e in estimates], **opts)
    c = torch.tensor([e.normal_scale for e in estimates], **opts)
    pp = torch.stack([_pad(e.prior_points, m, 0.0) for e in estimates])
    real = {"dtype": torch.bool, "device": opts["device"]}
    pm = torch.stack([_pad(torch.ones(e.prior_points.shape[0], **real), m, False)
                      for e in estimates])  # fmt: skip
    prior = fit_ellipsoid(pp, pm, 1.0 / c, unit_slope=True)
    gp = camera_gp(SquaredExponential(length_scale=ls, variance=s2), prior, kw["mask"],
                   kw["normal_mask"])  # fmt: skip
    points, normals = kw.pop("points"), kw.pop("normals")
    return gp.condition(points, normals, normal_scale=c, **kw)
