"""Shape-estimation measures: the paper's similarity, IoU and volume on a grid; Chamfer distance.

Volumes are measured by counting cell centres of a regular grid over the box ``[low, high]``
(``resolution`` cells per axis, any ``d``): a cell-centred count is an unbiased volume estimate
with an error of order ``surface area * cell size``. "Inside" means ``f < 0`` for a potential
(anything with the :class:`~torch_gpis.potential.Potential` interface or a plain callable
``(..., M, d) -> (..., M)``) or ray-parity inside for a watertight ``trimesh.Trimesh``
(:func:`torch_gpis.geometry.mesh.mesh_contains`; a mesh that is not watertight is an error).

Batching: a potential with batch shape ``(B,)`` is queried with grid points `(G, d)` (shared by
all objects) or `(B, G, d)` when the bounds themselves are batched `(B, d)`; results are `(B,)`.

Grid dtype and device: those of tensor bounds, else the ``dtype``/``device`` arguments, else
those of the potential's parameters (its first floating tensor attribute), else torch's default.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence

import torch

from torch_gpis._validation import (
    broadcast_shapes,
    check_floating,
    check_min_dim,
    check_same_device_dtype,
)
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.geometry.grid import CHUNK, _infer, evaluate_on_grid, grid_points


def inside(obj, points: torch.Tensor, chunk: int = CHUNK) -> torch.Tensor:
    """Bool `(..., G)`: ``f < 0`` for a potential/callable, ray-parity inside for a mesh."""
    trimesh = sys.modules.get("trimesh")  # a Trimesh exists only if trimesh was imported
    if trimesh is not None and isinstance(obj, trimesh.Trimesh):
        from torch_gpis.geometry.mesh import mesh_contains  # mesh needs the mesh extra

        return mesh_contains(obj, points)
    f = evaluate_on_grid(obj, points, chunk)
    if not bool(torch.isfinite(f).all()):
        raise InputDataError("the potential returned NaN or inf on the grid")
    return f < 0


def similarity_from_inside(
    est_inside: torch.Tensor, true_inside: torch.Tensor, dtype: torch.dtype | None = None
) -> torch.Tensor:
    """The paper's similarity ``(|E & T| - |E minus T|) / |T|`` from inside masks `(..., G)`.

    1 is perfect; ``0`` for an empty estimate; it goes negative when the estimate's false volume
    exceeds its true volume. Raises :class:`~torch_gpis.errors.InputDataError` if some true
    object has no volume on the grid (the measure is undefined there).
    """
    e, t = torch.broadcast_tensors(est_inside, true_inside)
    n_true = t.sum(-1)
    if bool((n_true == 0).any()):
        raise InputDataError(
            f"the true object is empty on the grid for {int((n_true == 0).sum())} batch "
            "member(s): the similarity is undefined; enlarge the grid or refine it"
        )
    both = (e & t).sum(-1)
    false = (e & ~t).sum(-1)
    return (both - false).to(dtype or torch.get_default_dtype()) / n_true


def iou_from_inside(
    est_inside: torch.Tensor, true_inside: torch.Tensor, dtype: torch.dtype | None = None
) -> torch.Tensor:
    """Intersection over union `(...)` of inside masks `(..., G)`; error if both are empty."""
    e, t = torch.broadcast_tensors(est_inside, true_inside)
    union = (e | t).sum(-1)
    if bool((union == 0).any()):
        raise InputDataError("both shapes are empty on the grid: IoU is undefined")
    return (e & t).sum(-1).to(dtype or torch.get_default_dtype()) / union


def _masks(estimate, truth, low, high, resolution, dim, dtype, device, chunk):
    dtype, device = _infer(low, high, dtype, device, estimate, truth)
    pts, _, cell = grid_points(low, high, resolution, dim, True, dtype, device)
    return inside(estimate, pts, chunk), inside(truth, pts, chunk), cell


def similarity(
    estimate,
    truth,
    low,
    high,
    resolution: int | Sequence[int] = 64,
    dim: int | None = None,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
    chunk: int = CHUNK,
) -> torch.Tensor:
    """The paper's Fig. 6 similarity ``(|E & T| - |E minus T|) / |T|`` measured on a grid.

    Args:
        estimate: The estimate (Potential, callable or watertight trimesh), batch ``(...)``.
        truth: The true object, same kinds; batch shapes broadcast.
        low: Lower grid corner, a float or `(..., d)`.
        high: Upper grid corner.
        resolution: Cells per axis.
        dim: ``d`` when the bounds are floats.
        dtype: Grid dtype when the bounds are floats; default: the potentials' (see module).
        device: Grid device when the bounds are floats; default: the potentials'.
        chunk: Grid points per potential call.

    Returns:
        `(...)` similarities (float).
    """
    e, t, cell = _masks(estimate, truth, low, high, resolution, dim, dtype, device, chunk)
    return similarity_from_inside(e, t, cell.dtype)


def iou(
    estimate,
    truth,
    low,
    high,
    resolution: int | Sequence[int] = 64,
    dim: int | None = None,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
    chunk: int = CHUNK,
) -> torch.Tensor:
    """Intersection over union `(...)` of two shapes on a grid (arguments as :func:`similarity`)."""
    e, t, cell = _masks(estimate, truth, low, high, resolution, dim, dtype, device, chunk)
    return iou_from_inside(e, t, cell.dtype)


def volume(
    shape,
    low,
    high,
    resolution: int | Sequence[int] = 64,
    dim: int | None = None,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
    chunk: int = CHUNK,
) -> torch.Tensor:
    """Volume (area in 2-D) `(...)` of ``f < 0`` inside the box, by cell counting."""
    dtype, device = _infer(low, high, dtype, device, shape)
    pts, _, cell = grid_points(low, high, resolution, dim, True, dtype, device)
    return inside(shape, pts, chunk).sum(-1).to(cell.dtype) * cell


def chamfer_distance(
    a: torch.Tensor,
    b: torch.Tensor,
    mask_a: torch.Tensor | None = None,
    mask_b: torch.Tensor | None = None,
    squared: bool = False,
    chunk: int = 4096,
) -> torch.Tensor:
    """Symmetric Chamfer distance between point sets (e.g. points sampled on two surfaces).

    ``0.5 * (mean_{p in A} min_{q in B} |p - q| + mean_{q in B} min_{p in A} |p - q|)``, in the
    points' units (squared distances if ``squared``).

    Args:
        a: Points `(..., N, d)`.
        b: Points `(..., M, d)`; batch shapes broadcast.
        mask_a: Optional `(..., N)` bool of real points in ``a`` (padding is ignored).
        mask_b: Optional `(..., M)` bool of real points in ``b``.
        squared: Average squared instead of plain distances.
        chunk: Rows of ``a`` per distance block (bounds memory at ``chunk * M``).

    Returns:
        `(...)` distances.
    """
    for name, t in (("a", a), ("b", b)):
        check_floating(name, t)
        check_min_dim(name, t, 2, "(..., N, d)")
        if not bool(torch.isfinite(t).all()):
            raise InputDataError(f"`{name}` holds NaN or inf")
    check_same_device_dtype("b", b, "a", a)
    if a.shape[-1] != b.shape[-1]:
        raise ShapeError(f"`a` and `b` must share d, got {tuple(a.shape)} and {tuple(b.shape)}")
    batch = broadcast_shapes(a.shape[:-2], b.shape[:-2])
    a = a.expand(batch + a.shape[-2:])
    b = b.expand(batch + b.shape[-2:])
    ma = torch.ones(a.shape[:-1], dtype=torch.bool, device=a.device) if mask_a is None else mask_a
    mb = torch.ones(b.shape[:-1], dtype=torch.bool, device=b.device) if mask_b is None else mask_b
    ma, mb = ma.expand(a.shape[:-1]), mb.expand(b.shape[:-1])
    if bool((ma.sum(-1) == 0).any()) or bool((mb.sum(-1) == 0).any()):
        raise InputDataError("each batch member needs at least one unmasked point in `a` and `b`")
    inf = torch.tensor(math.inf, dtype=a.dtype, device=a.device)
    a_to_b, b_to_a = [], torch.full(b.shape[:-1], math.inf, dtype=a.dtype, device=a.device)
    for i in range(0, a.shape[-2], chunk):
        dist = torch.cdist(a[..., i : i + chunk, :], b)  # (..., c, M)
        if squared:
            dist = dist.square()
        dist = torch.where(mb.unsqueeze(-2), dist, inf)
        a_to_b.append(dist.min(-1).values)
        dist = torch.where(ma[..., i : i + chunk].unsqueeze(-1), dist, inf)
        b_to_a = torch.minimum(b_to_a, dist.min(-2).values)
    a_to_b = torch.cat(a_to_b, -1)

    def masked_mean(v: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        return torch.where(m, v, torch.zeros((), dtype=v.dtype, device=v.device)).sum(-1) / m.sum(
            -1
        )

    return 0.5 * (masked_mean(a_to_b, ma) + masked_mean(b_to_a, mb))
