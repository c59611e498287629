"""Regular grids over a box and potentials evaluated on them, in chunks."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from torch_gpis._validation import (
    check_floating,
    check_min_dim,
)
from torch_gpis.errors import ArgumentTypeError, InputDataError, ShapeError
from torch_gpis.potential import Potential

CHUNK = 2**16  # grid points per potential call (bounds the memory of GP cross-covariances)


def _infer(low, high, dtype, device, *objs):
    """dtype/device for a grid: given, else the bounds', else the first Potential's.

    Potentials report theirs (:class:`~torch_gpis.potential.Potential`), so float64 potentials
    get float64 grids without asking; plain callables and meshes get the torch default.
    """
    if dtype is not None or any(isinstance(t, torch.Tensor) for t in (low, high)):
        return dtype, device
    for obj in objs:
        if isinstance(obj, Potential):
            return obj.dtype, device if device is not None else obj.device
    return dtype, device


def _bounds(low, high, dim, dtype, device):
    """``low``, ``high`` as `(..., d)` tensors on a common dtype/device."""
    ref = next((t for t in (low, high) if isinstance(t, torch.Tensor)), None)
    if ref is not None:
        dtype, device = ref.dtype, ref.device
    dtype = dtype or torch.get_default_dtype()
    lo = torch.as_tensor(low, dtype=dtype, device=device)
    hi = torch.as_tensor(high, dtype=dtype, device=device)
    if lo.dim() == 0 and hi.dim() == 0:
        if dim is None:
            raise ShapeError("`dim` is required when `low` and `high` are scalars")
        lo, hi = lo.expand(dim), hi.expand(dim)
    lo, hi = torch.broadcast_tensors(lo.reshape(lo.shape or (1,)), hi.reshape(hi.shape or (1,)))
    if dim is not None and lo.shape[-1] != dim:
        if lo.shape[-1] != 1:
            raise ShapeError(
                f"`low`/`high` must have last dimension d={dim}, got {tuple(lo.shape)}"
            )
        lo, hi = lo.expand(*lo.shape[:-1], dim), hi.expand(*hi.shape[:-1], dim)
    if not bool(torch.isfinite(lo).all() and torch.isfinite(hi).all()) or bool((hi <= lo).any()):
        raise InputDataError("`high` must be finite and > `low` on every axis")
    return lo, hi


def _resolution(resolution, d: int) -> tuple[int, ...]:
    res = (resolution,) * d if isinstance(resolution, int) else tuple(resolution)
    if len(res) != d or not all(isinstance(r, int) and r >= 2 for r in res):
        raise InputDataError(f"`resolution` must be an int >= 2 or {d} of them, got {resolution!r}")
    return res


def grid_points(
    low,
    high,
    resolution: int | Sequence[int],
    dim: int | None = None,
    centered: bool = True,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> tuple[torch.Tensor, tuple[int, ...], torch.Tensor]:
    """A regular grid over the box ``[low, high]`` (C order: last axis fastest).

    Args:
        low: Lower corner, a float or `(..., d)` (batched boxes give batched grids).
        high: Upper corner, same rules.
        resolution: Points per axis (int or ``d`` ints).
        dim: ``d``; required when ``low`` and ``high`` are floats.
        centered: Cell centres (for volumes) if True, else ``linspace`` including the corners
            (for marching cubes).
        dtype: Dtype when the bounds are not tensors (default: the torch default).
        device: Device when the bounds are not tensors.

    Returns:
        ``points`` `(..., G, d)`, the per-axis ``shape`` (product ``G``), and the cell volume
        `(...)` (grid spacing product for ``centered=False``).
    """
    lo, hi = _bounds(low, high, dim, dtype, device)
    d = lo.shape[-1]
    res = _resolution(resolution, d)
    axes = []
    for r in res:
        i = torch.arange(r, dtype=lo.dtype, device=lo.device)
        axes.append((i + 0.5) / r if centered else i / (r - 1))
    unit = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, d)  # (G, d)
    span = hi - lo
    pts = lo.unsqueeze(-2) + span.unsqueeze(-2) * unit
    cells = torch.tensor(res, dtype=lo.dtype, device=lo.device) - (0 if centered else 1)
    cell = torch.prod(span / cells, dim=-1)
    if lo.dim() == 1:
        pts = pts.reshape(-1, d)
    return pts, res, cell


def _values(obj, x: torch.Tensor) -> torch.Tensor:
    mean = getattr(obj, "mean", None)
    if callable(mean):
        return mean(x)
    if callable(obj):
        return obj(x)
    raise ArgumentTypeError(f"expected a Potential or a callable, got {type(obj)!r}")


def evaluate_on_grid(potential, points: torch.Tensor, chunk: int = CHUNK) -> torch.Tensor:
    """Potential values at grid points `(..., G, d)`, in chunks of ``chunk`` points."""
    check_floating("points", points)
    check_min_dim("points", points, 2, "(..., G, d)")
    out = [
        _values(potential, points[..., i : i + chunk, :]) for i in range(0, points.shape[-2], chunk)
    ]
    return torch.cat(out, dim=-1)
