"""Surfaces of potentials and meshes: marching cubes, contours, export, sampling, inside tests.

* :func:`marching_cubes` extracts the zero set of any potential on a grid (scikit-image's
  Lewiner marching cubes, one call per object on the CPU: scikit-image works on NumPy arrays,
  so the grid values are copied to the host once; the potential itself is evaluated batched on
  its own device). Faces are oriented outward; the grid is padded with a positive layer so the
  mesh is closed even where the object reaches the grid's boundary. Vertices can be projected
  onto ``f = 0`` by Newton steps along the potential's gradient.
* :func:`contours` does the same in 2-D (``skimage.measure.find_contours``).
* :func:`sample_potential_surface` samples points on the zero set of a potential (any of
  d = 1, 2, 3) uniformly by area of the extracted surface, projects them onto ``f = 0`` and
  returns the potential's normalised gradients as outward normals.
* :func:`sample_mesh_surface`, :func:`mesh_contains` (ray parity, batched in
  torch; watertightness is checked), :func:`load_pybullet_mesh` (pybullet_data's duck, bunny,
  ... scaled to a size) and :func:`save_mesh` work on ``trimesh.Trimesh`` meshes.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import numpy as np
import torch

from torch_gpis._optional import require
from torch_gpis._validation import check_floating, check_min_dim
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.geometry.grid import CHUNK, _bounds, _infer, evaluate_on_grid, grid_points
from torch_gpis.potential import Potential

trimesh = require("trimesh", extra="mesh")

__all__ = [
    "contours",
    "load_pybullet_mesh",
    "marching_cubes",
    "mesh_contains",
    "project_to_surface",
    "sample_mesh_surface",
    "sample_potential_surface",
    "save_mesh",
]


def _grid_values(potential, low, high, resolution, dim, dtype, device, chunk):
    """Vertex-grid values `(..., R_1, ..., R_d)` (NumPy per object later), corner and step."""
    dtype, device = _infer(low, high, dtype, device, potential)
    pts, res, _ = grid_points(low, high, resolution, dim, False, dtype, device)
    f = evaluate_on_grid(potential, pts, chunk)
    if not bool(torch.isfinite(f).all()):
        raise InputDataError("the potential returned NaN or inf on the grid")
    lo = pts[..., 0, :]
    step = (pts[..., -1, :] - lo) / (torch.tensor(res, dtype=lo.dtype, device=lo.device) - 1)
    return f.reshape(f.shape[:-1] + res), lo, step


def _per_object(values: torch.Tensor, lo: torch.Tensor, step: torch.Tensor, d: int):
    """Iterate over the flattened batch: (index, values (R,)*d as NumPy, lo, step as NumPy)."""
    batch = values.shape[:-d]
    flat = values.reshape((-1,) + values.shape[-d:]).detach().cpu().numpy()
    lo = lo.expand(batch + (d,)).reshape(-1, d).detach().cpu().numpy()
    step = step.expand(batch + (d,)).reshape(-1, d).detach().cpu().numpy()
    return batch, [(i, flat[i], lo[i], step[i]) for i in range(flat.shape[0])]


def _pad(v: np.ndarray) -> np.ndarray:
    """Pad with a positive layer (outside) so extracted surfaces are closed."""
    return np.pad(v, 1, mode="constant", constant_values=max(1.0, float(v.max())))


def _no_surface(i: int):
    return InputDataError(
        f"object {i}: the potential has no zero crossing on the grid (no surface to extract); "
        "enlarge or refine the grid"
    )


def marching_cubes(
    potential,
    low,
    high,
    resolution: int | Sequence[int] = 64,
    project: int = 2,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
    chunk: int = CHUNK,
) -> trimesh.Trimesh | list[trimesh.Trimesh]:
    """Triangle mesh of the zero set ``f = 0`` of a 3-D potential.

    Args:
        potential: A Potential (or callable) with batch shape ``(...)``.
        low: Grid lower corner, a float or `(..., 3)`.
        high: Grid upper corner.
        resolution: Grid points per axis.
        project: Newton steps that move the vertices onto ``f = 0`` (0: keep the linear
            interpolation of marching cubes).
        dtype: Grid dtype when the bounds are floats (default: the potential's).
        device: Grid device when the bounds are floats (default: the potential's).
        chunk: Grid points per potential call.

    Returns:
        One ``trimesh.Trimesh`` for an unbatched potential, else a flat list over the batch
        (C order). Faces are oriented outward (positive volume).

    Raises:
        InputDataError: The potential does not cross zero on the grid for some object.
    """
    _mc = require("skimage.measure", extra="mesh").marching_cubes

    values, lo, step = _grid_values(potential, low, high, resolution, 3, dtype, device, chunk)
    batch, items = _per_object(values, lo, step, 3)
    verts, faces = [], []
    for i, v, lo_i, st_i in items:
        if not (v.min() < 0 < v.max()):
            raise _no_surface(i)
        # gradient_direction="descent" with f < 0 inside orients faces outward.
        vv, ff, _, _ = _mc(_pad(v), level=0.0, spacing=tuple(st_i))
        verts.append(vv - st_i + lo_i)
        faces.append(ff)
    verts = _project_padded(potential, verts, batch, lo, project, float(step.max()))
    meshes = [trimesh.Trimesh(v, f, process=False) for v, f in zip(verts, faces, strict=True)]
    return meshes[0] if len(batch) == 0 else meshes


def contours(
    potential,
    low,
    high,
    resolution: int | Sequence[int] = 128,
    project: int = 2,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
    chunk: int = CHUNK,
) -> list[torch.Tensor] | list[list[torch.Tensor]]:
    """Closed polylines of the zero set of a 2-D potential (``skimage.measure.find_contours``).

    Args:
        potential: A Potential (or callable) with batch shape ``(...)``.
        low: Grid lower corner, a float or `(..., 2)`.
        high: Grid upper corner.
        resolution: Grid points per axis.
        project: Newton steps onto ``f = 0``.
        dtype: Grid dtype when the bounds are floats (default: the potential's).
        device: Grid device when the bounds are floats (default: the potential's).
        chunk: Grid points per potential call.

    Returns:
        For an unbatched potential, a list of `(n_k, 2)` polylines (first point repeated last);
        else one such list per object (flat over the batch).
    """
    find_contours = require("skimage.measure", extra="mesh").find_contours

    values, lo, step = _grid_values(potential, low, high, resolution, 2, dtype, device, chunk)
    batch, items = _per_object(values, lo, step, 2)
    out, lengths = [], []
    for i, v, lo_i, st_i in items:
        if not (v.min() < 0 < v.max()):
            raise _no_surface(i)
        cs = [c * st_i - st_i + lo_i for c in find_contours(_pad(v), 0.0)]
        out.append(cs)
        lengths.append([len(c) for c in cs])
    flat = [np.concatenate(cs, 0) for cs in out]
    flat = _project_padded(potential, flat, batch, lo, project, float(step.max()))
    result = []
    for pts, ls in zip(flat, lengths, strict=True):
        result.append(list(torch.split(torch.as_tensor(pts, dtype=lo.dtype, device=lo.device), ls)))
    return result[0] if len(batch) == 0 else result


def project_to_surface(
    potential, x: torch.Tensor, steps: int = 3, max_step: float | None = None
) -> torch.Tensor:
    """Move points `(..., M, d)` onto ``f = 0`` by Newton steps ``x -= f grad f / |grad f|^2``.

    Args:
        potential: The potential.
        x: Starting points near the surface.
        steps: Number of Newton steps.
        max_step: Largest move per step (guards against flat regions), default unlimited.

    Returns:
        The projected points, same shape as ``x``.
    """
    for _ in range(steps):
        f, g = potential.mean_and_grad(x)
        g2 = (g * g).sum(-1).clamp_min(torch.finfo(x.dtype).tiny)
        dx = (f / g2).unsqueeze(-1) * g
        if max_step is not None:
            n = dx.norm(dim=-1, keepdim=True)
            dx = dx * (max_step / n.clamp_min(max_step))
        x = x - dx
    return x


def _project_padded(
    potential, pts: list[np.ndarray], batch, lo: torch.Tensor, steps: int, max_step: float
):
    """Project per-object point arrays onto f = 0 with one batched potential call per step."""
    if steps <= 0:
        return pts
    d = lo.shape[-1]
    n_max = max(len(p) for p in pts)
    pad = np.zeros((len(pts), n_max, d))
    for i, p in enumerate(pts):
        pad[i, : len(p)] = p
        pad[i, len(p) :] = p[0]
    x = torch.as_tensor(pad, dtype=lo.dtype, device=lo.device).reshape(batch + (n_max, d))
    # One grid cell is the furthest a vertex needs to move; the cap guards flat regions.
    x = (
        project_to_surface(potential, x, steps, max_step)
        .detach()
        .reshape(-1, n_max, d)
        .cpu()
        .numpy()
    )
    return [x[i, : len(p)] for i, p in enumerate(pts)]


def _sample_triangles(v: torch.Tensor, f: torch.Tensor, n: int, generator):
    """Area-uniform points `(n, 3)` and face indices on a triangle mesh."""
    tri = v[f]  # (F, 3, 3)
    area = 0.5 * torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).norm(dim=-1)
    idx = torch.multinomial(area, n, replacement=True, generator=generator)
    u = torch.rand(n, 2, generator=generator, dtype=v.dtype, device=v.device)
    flip = u.sum(-1) > 1
    u = torch.where(flip.unsqueeze(-1), 1 - u, u)
    t = tri[idx]
    return t[:, 0] + u[:, :1] * (t[:, 1] - t[:, 0]) + u[:, 1:] * (t[:, 2] - t[:, 0]), idx


def sample_potential_surface(
    potential,
    n: int,
    low,
    high,
    resolution: int | Sequence[int] | None = None,
    dim: int | None = None,
    generator: torch.Generator | None = None,
    project: int = 3,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Points on the zero set of a potential with outward normals from its gradient.

    The zero set is extracted on a grid (marching cubes in 3-D, contours in 2-D, sign changes
    in 1-D), sampled uniformly by area/length, projected onto ``f = 0`` with Newton steps and
    given the normals ``grad f / |grad f|``. Sampling is therefore uniform on the extracted
    surface up to the projection's small displacement.

    Args:
        potential: A Potential with batch shape ``(...)``.
        n: Points per object.
        low: Grid lower corner, a float or `(..., d)`.
        high: Grid upper corner.
        resolution: Grid points per axis (default 64 in 3-D, 256 in 2-D, 4096 in 1-D).
        dim: ``d`` when the bounds are floats (default 3).
        generator: Optional generator (on the points' device).
        project: Newton steps onto ``f = 0``.
        dtype: Grid dtype when the bounds are floats (default: the potential's).
        device: Grid device when the bounds are floats (default: the potential's).

    Returns:
        ``points`` and unit ``normals``, both `(..., n, d)`.
    """
    if not isinstance(n, int) or n < 1:
        raise InputDataError(f"`n` must be a positive int, got {n!r}")
    dtype, device = _infer(low, high, dtype, device, potential)
    lo_t, hi_t = _bounds(low, high, dim if dim is not None else _dim_of(low, high), dtype, device)
    d, like = lo_t.shape[-1], lo_t
    res = resolution or {1: 4096, 2: 256, 3: 64}.get(d, 2)
    max_step = float((hi_t - lo_t).max()) / ((res if isinstance(res, int) else min(res)) - 1)
    if d == 3:
        meshes = marching_cubes(potential, low, high, res, 0, dtype, device)
        meshes = meshes if isinstance(meshes, list) else [meshes]
        samples = []
        for m in meshes:
            v = torch.tensor(np.array(m.vertices), dtype=like.dtype, device=like.device)
            f = torch.tensor(np.array(m.faces), dtype=torch.long, device=like.device)
            samples.append(_sample_triangles(v, f, n, generator)[0])
    elif d == 2:
        cs = contours(potential, low, high, res, 0, dtype, device)
        nested = isinstance(cs[0], list)
        cs = cs if nested else [cs]
        samples = []
        for polys in cs:
            a = torch.cat([p[:-1] for p in polys])
            b = torch.cat([p[1:] for p in polys])
            seg = (b - a).norm(dim=-1)
            idx = torch.multinomial(seg, n, replacement=True, generator=generator)
            t = torch.rand(n, 1, generator=generator, dtype=a.dtype, device=a.device)
            samples.append(a[idx] + t * (b[idx] - a[idx]))
    elif d == 1:
        values, lo, step = _grid_values(potential, low, high, res, 1, dtype, device, CHUNK)
        _, items = _per_object(values, lo, step, 1)
        samples = []
        for i, v, lo_i, st_i in items:
            k = np.nonzero(np.sign(v[:-1]) != np.sign(v[1:]))[0]
            if len(k) == 0:
                raise _no_surface(i)
            x0 = lo_i[0] + st_i[0] * (k + v[k] / (v[k] - v[k + 1]))
            pick = torch.randint(len(k), (n,), generator=generator, device=like.device)
            samples.append(torch.as_tensor(x0, dtype=like.dtype, device=like.device)[pick, None])
    else:
        raise ShapeError(f"surface sampling supports d = 1, 2 or 3, got d = {d}")
    pts = torch.stack(samples)
    batch = _potential_batch(potential, pts, lo_t)
    pts = pts.reshape(batch + (n, d))
    pts = project_to_surface(potential, pts, project, max_step)
    _, g = potential.mean_and_grad(pts)
    gn = g.norm(dim=-1, keepdim=True)
    if bool((gn <= 0).any()):
        raise InputDataError("the potential's gradient vanishes at a sampled surface point")
    return pts.detach(), (g / gn).detach()


def _dim_of(low, high) -> int:
    for t in (low, high):
        if isinstance(t, torch.Tensor) and t.dim() > 0:
            return t.shape[-1]
    return 3


def _potential_batch(potential, pts: torch.Tensor, lo_t: torch.Tensor) -> tuple[int, ...]:
    """The batch shape the samples `(B_flat, n, d)` belong to.

    That of the grid values: the potential's batch shape (for a
    :class:`~torch_gpis.potential.Potential`; a plain callable counts as unbatched) broadcast
    with the bounds' batch shape.
    """
    own = potential.batch_shape if isinstance(potential, Potential) else torch.Size()
    shape = tuple(torch.broadcast_shapes(own, lo_t.shape[:-1]))
    if math.prod(shape) != pts.shape[0]:
        raise ShapeError(
            f"the grid values hold {pts.shape[0]} objects, but the potential's batch {tuple(own)} "
            f"and the bounds' {tuple(lo_t.shape[:-1])} give {shape}"
        )
    return shape


# ------------------------------------------------------------------------------------------------
# meshes


def save_mesh(mesh: trimesh.Trimesh, path: str | os.PathLike) -> None:
    """Write a mesh; the format follows the file extension (``.obj``, ``.stl``, ``.ply``...)."""
    mesh.export(os.fspath(path))


def sample_mesh_surface(
    mesh: trimesh.Trimesh | Sequence[trimesh.Trimesh],
    n: int,
    generator: torch.Generator | None = None,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Area-uniform points on a mesh with its face normals.

    Args:
        mesh: A ``trimesh.Trimesh`` or a sequence of ``B`` of them.
        n: Points per mesh.
        generator: Optional generator.
        dtype: Output dtype (default the torch default).
        device: Output device.

    Returns:
        ``points`` and unit ``normals``, `(n, 3)` or `(B, n, 3)`.
    """
    if not isinstance(n, int) or n < 1:
        raise InputDataError(f"`n` must be a positive int, got {n!r}")
    single = isinstance(mesh, trimesh.Trimesh)
    meshes = [mesh] if single else list(mesh)
    dtype = dtype or torch.get_default_dtype()
    pts, nrm = [], []
    for m in meshes:
        v = torch.tensor(np.array(m.vertices), dtype=dtype, device=device)
        f = torch.tensor(np.array(m.faces), dtype=torch.long, device=device)
        p, idx = _sample_triangles(v, f, n, generator)
        pts.append(p)
        nrm.append(torch.tensor(np.array(m.face_normals), dtype=dtype, device=device)[idx])
    if single:
        return pts[0], nrm[0]
    return torch.stack(pts), torch.stack(nrm)


def mesh_contains(mesh: trimesh.Trimesh, points: torch.Tensor, chunk: int = 2**24) -> torch.Tensor:
    """Inside test `(..., M)` bool for points `(..., M, 3)` of a watertight mesh (ray parity).

    A vertical ray from each point upward crosses a closed surface an odd number of times iff
    the point is inside. Points sharing a column ``(x, y)`` (a grid's) share one set of
    ray-triangle hits, so a grid costs ``O(R^2 F + M log F)`` instead of ``O(M F)``. Rays are
    shifted sideways by ``1e-9`` of the mesh size in a generic direction so that they do not
    pass exactly through the edges or vertices of meshes with round-number coordinates.
    Runs batched in torch on the points' device.

    Args:
        mesh: A watertight ``trimesh.Trimesh``.
        points: Query points `(..., M, 3)`.
        chunk: Column-triangle pairs per block (bounds memory).

    Returns:
        `(..., M)` bool, True inside.

    Raises:
        InputDataError: The mesh is not watertight (its inside, hence its volume, is undefined;
            :func:`load_pybullet_mesh` merges seam vertices, which fixes pybullet_data's duck).
    """
    if not mesh.is_watertight:
        raise InputDataError(
            "`mesh` is not watertight, so its inside (volume) is undefined; repair it first "
            "(e.g. mesh.merge_vertices(merge_tex=True, merge_norm=True) or "
            "trimesh.repair.fill_holes)"
        )
    check_floating("points", points)
    check_min_dim("points", points, 2, "(..., M, 3)")
    if points.shape[-1] != 3:
        raise ShapeError(f"`points` must have shape (..., M, 3), got {tuple(points.shape)}")
    if not bool(torch.isfinite(points).all()):
        raise InputDataError("`points` holds NaN or inf")
    tri = torch.tensor(np.asarray(mesh.triangles), dtype=points.dtype, device=points.device)
    flat = points.reshape(-1, 3)
    cols, col_of = torch.unique(flat[:, :2], dim=0, return_inverse=True)  # (C, 2), (M,)
    shift = (
        1e-9
        * float(mesh.scale)
        * torch.tensor([0.318309886, 0.577215665], dtype=tri.dtype, device=tri.device)
    )
    cols = cols + shift
    # Points grouped by column into a padded (C, K) table of heights.
    order = torch.argsort(col_of, stable=True)
    counts = torch.bincount(col_of, minlength=cols.shape[0])
    start = torch.cumsum(counts, 0) - counts
    rank = torch.empty_like(col_of)
    rank[order] = torch.arange(flat.shape[0], device=flat.device) - start[col_of[order]]
    heights = torch.full(
        (cols.shape[0], int(counts.max())), math.inf, dtype=flat.dtype, device=flat.device
    )
    heights[col_of, rank] = flat[:, 2]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]  # (F, 3)
    e1, e2 = (b - a)[:, :2], (c - a)[:, :2]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]  # (F,); 0 for vertical faces
    ok = det.abs() > 0
    inv = torch.where(ok, 1.0 / torch.where(ok, det, torch.ones_like(det)), torch.zeros_like(det))
    above = torch.empty_like(heights, dtype=torch.long)
    rows = max(1, chunk // tri.shape[0])
    for i in range(0, cols.shape[0], rows):
        q = cols[i : i + rows, None, :] - a[None, :, :2]  # (c, F, 2)
        u = (q[..., 0] * e2[:, 1] - q[..., 1] * e2[:, 0]) * inv
        v = (e1[:, 0] * q[..., 1] - e1[:, 1] * q[..., 0]) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1)
        z = a[:, 2] + u * (b[:, 2] - a[:, 2]) + v * (c[:, 2] - a[:, 2])
        z = torch.where(hit, z, torch.full_like(z, math.inf)).sort(-1).values
        n_hit = hit.sum(-1, keepdim=True)
        below = torch.searchsorted(z, heights[i : i + rows].contiguous(), right=True)
        above[i : i + rows] = n_hit - below.clamp(max=n_hit)
    inside = (above % 2 == 1)[col_of, rank]
    return inside.reshape(points.shape[:-1])


def load_pybullet_mesh(name: str, size: float = 0.1, center: bool = True) -> trimesh.Trimesh:
    """A mesh from ``pybullet_data`` scaled so that its largest extent is ``size`` metres.

    Seam vertices (duplicated for texture coordinates or normals) are merged so that meshes such
    as ``duck.obj`` become watertight.

    Args:
        name: ``"duck"``, ``"bunny"`` or any mesh file name inside ``pybullet_data``.
        size: Largest bounding-box extent after scaling (metres).
        center: Move the bounding-box centre to the origin.

    Returns:
        The ``trimesh.Trimesh``.
    """
    pybullet_data = require("pybullet_data", extra="sim")
    if not (isinstance(size, (int, float)) and math.isfinite(size) and size > 0):
        raise InputDataError(f"`size` must be a finite float > 0, got {size!r}")
    fname = name if os.path.splitext(name)[1] else f"{name}.obj"
    path = os.path.join(pybullet_data.getDataPath(), fname)
    if not os.path.isfile(path):
        raise InputDataError(f"`name`: no mesh {fname!r} in pybullet_data")
    mesh = trimesh.load(path, force="mesh")
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    if center:
        mesh.apply_translation(-mesh.bounds.mean(axis=0))
    mesh.apply_scale(size / float(mesh.extents.max()))
    return mesh
