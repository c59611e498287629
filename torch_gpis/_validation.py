"""Cheap input checks shared by the whole package.

Each check raises an error that names the offending argument and states what was expected and
what was received. Checks that need the tensor's values (finiteness) sync the GPU once; they are
still on by default because a silent NaN is worse than a sync.
"""

from __future__ import annotations

import numpy as np
import torch

from torch_gpis.errors import ArgumentTypeError, DeviceDtypeError, InputDataError, ShapeError


def as_tensor(
    name: str, value, like: torch.Tensor | None = None, like_name: str = "points"
) -> torch.Tensor:
    """Return ``value`` as a floating tensor (on ``like``'s device/dtype when given).

    Python numbers are converted straight to ``like``'s dtype (never through float32, which
    would round e.g. ``1e-2``); tensors must already match ``like``.
    """
    if isinstance(value, torch.Tensor):
        if like is not None:
            check_same_device_dtype(name, value, like_name, like)
        elif not value.is_floating_point():
            return value.to(torch.get_default_dtype())
        return value
    opts = {} if like is None else {"dtype": like.dtype, "device": like.device}
    try:
        t = torch.as_tensor(value, **opts)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ArgumentTypeError(
            f"`{name}` must be a tensor or a number, got {type(value)!r}"
        ) from exc
    return t if t.is_floating_point() else t.to(torch.get_default_dtype())


def check_floating(name: str, t: torch.Tensor) -> None:
    """Raise ``TypeError`` unless ``t`` is a floating-point tensor."""
    if not isinstance(t, torch.Tensor):
        raise ArgumentTypeError(f"`{name}` must be a torch.Tensor, got {type(t)!r}")
    if not t.is_floating_point():
        raise ArgumentTypeError(f"`{name}` must be a floating-point tensor, got dtype {t.dtype}")


def check_finite(name: str, t: torch.Tensor) -> None:
    """Raise :class:`InputDataError` if ``t`` holds NaN or inf."""
    if not bool(torch.isfinite(t).all()):
        bad = int((~torch.isfinite(t)).sum())
        raise InputDataError(f"`{name}` holds {bad} non-finite value(s) (NaN or inf)")


def check_min_dim(name: str, t: torch.Tensor, ndim: int, shape_doc: str) -> None:
    """Raise :class:`ShapeError` unless ``t.dim() >= ndim``."""
    if t.dim() < ndim:
        raise ShapeError(f"`{name}` must have shape {shape_doc}, got {tuple(t.shape)}")


def check_same_device_dtype(name: str, t: torch.Tensor, ref_name: str, ref: torch.Tensor) -> None:
    """Raise :class:`DeviceDtypeError` unless ``t`` and ``ref`` share device and dtype."""
    if t.device != ref.device:
        raise DeviceDtypeError(
            f"`{name}` is on {t.device} but `{ref_name}` is on {ref.device}; move them together"
        )
    if t.dtype != ref.dtype:
        raise DeviceDtypeError(f"`{name}` has dtype {t.dtype} but `{ref_name}` has {ref.dtype}")


def check_device(
    name: str, device, types: tuple[str, ...] = ("cpu", "cuda", "mps")
) -> torch.device:
    """``device`` as a torch device of one of ``types`` that exists on this machine."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise InputDataError(
            f"`{name}` must be a torch device ('cpu', 'cuda', 'cuda:1'), got {device!r}"
        ) from None
    if dev.type not in types:
        raise InputDataError(f"`{name}` {device!r}: device type {dev.type!r} is not supported "
                             f"(one of {', '.join(types)})")  # fmt: skip
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise InputDataError(f"`{name}` {device!r} needs CUDA: CUDA is not available")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise InputDataError(
                f"`{name}` {device!r}: only {torch.cuda.device_count()} CUDA device(s)"
            )
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise InputDataError(f"`{name}` {device!r} needs MPS: MPS is not available")
    return dev


def check_positive(name: str, value: float | torch.Tensor) -> None:
    """Raise :class:`InputDataError` unless every entry of ``value`` is finite and > 0."""
    t = torch.as_tensor(value)
    if not bool(torch.isfinite(t).all()) or not bool((t > 0).all()):
        raise InputDataError(f"`{name}` must be finite and > 0, got {value}")


def check_points(name: str, points: torch.Tensor, d: int | None = None) -> torch.Tensor:
    """Validate a point tensor of shape ``(..., N, d)`` and return it."""
    check_floating(name, points)
    check_min_dim(name, points, 2, "(..., N, d)")
    if d is not None and points.shape[-1] != d:
        raise ShapeError(
            f"`{name}` must have last dimension d={d}, got shape {tuple(points.shape)}"
        )
    if points.shape[-1] < 1:
        raise ShapeError(f"`{name}` must have d >= 1, got shape {tuple(points.shape)}")
    check_finite(name, points)
    return points


def broadcast_shapes(*shapes) -> torch.Size:
    """Broadcast shapes (``torch.broadcast_shapes`` imports sympy on first use: ~1 s).

    Raises:
        ShapeError: The shapes do not broadcast.
    """
    try:
        return torch.Size(np.broadcast_shapes(*[tuple(s) for s in shapes]))
    except ValueError as exc:
        raise ShapeError(f"shapes {[tuple(s) for s in shapes]} do not broadcast") from exc


def broadcast_arg(name: str, t: torch.Tensor, shape) -> torch.Tensor:
    """``t`` broadcast to ``shape`` (a view).

    Raises:
        ShapeError: Naming ``name``, when it does not broadcast.
    """
    try:
        return torch.broadcast_to(t, shape)
    except RuntimeError as exc:
        raise ShapeError(
            f"`{name}` of shape {tuple(t.shape)} does not broadcast to {tuple(shape)}"
        ) from exc


def check_mask(name: str, mask, lead: torch.Size, like: torch.Tensor) -> torch.Tensor:
    """A bool mask broadcast to ``lead`` on ``like``'s device (all True when ``mask`` is None)."""
    if mask is None:
        return torch.ones(lead, dtype=torch.bool, device=like.device)
    if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
        raise ArgumentTypeError(f"`{name}` must be a bool tensor of shape {tuple(lead)}")
    if mask.device != like.device:
        raise DeviceDtypeError(f"`{name}` is on {mask.device} but the data is on {like.device}")
    return broadcast_arg(name, mask, lead)


def check_normals(normals: torch.Tensor, points: torch.Tensor) -> None:
    """``normals`` must be a floating tensor shaped, placed and typed like ``points``."""
    check_floating("normals", normals)
    check_same_device_dtype("normals", normals, "points", points)
    if normals.shape != points.shape:
        raise ShapeError(
            f"`normals` must have the shape of `points` {tuple(points.shape)}, "
            f"got {tuple(normals.shape)}"
        )
