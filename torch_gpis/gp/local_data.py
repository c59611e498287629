"""Observations for :class:`~torch_gpis.gp.local.LocalGPIS`: checked, broadcast, flattened.

The local experts are conditioned lazily (on first use), so everything a user can get wrong is
checked here, when :meth:`~torch_gpis.gp.local.LocalGPIS.condition` is called.
"""

from __future__ import annotations

import math

import torch

from torch_gpis._validation import (
    as_tensor,
    broadcast_shapes,
    check_floating,
    check_mask,
    check_min_dim,
    check_same_device_dtype,
)
from torch_gpis.errors import InputDataError, ShapeError

# Normals whose length differs from 1 by more than this (relative) are rejected at condition time.
NORMAL_TOL = {torch.float64: 1e-6, torch.float32: 1e-4}


class LocalData:
    """All observations of all objects, flattened to `(B, N, ...)` with a per-object prior."""

    def __init__(self, x, n, pn, nn, m, nm, y, scale, pv=None, pg=None):
        self.x, self.n, self.pn, self.nn = x, n, pn, nn
        self.m, self.nm, self.y, self.scale = m, nm, y, scale
        # the coarse level's mean `(B, N)` and gradient `(B, N, d)` at the points (or None):
        # the prior mean of the local experts
        self.pv, self.pg = pv, pg

    def take(self, idx: torch.Tensor, valid: torch.Tensor) -> LocalData:
        """The observations at per-object indices ``idx`` `(B, n)`; ``valid`` `(B, n)` the mask."""

        def t(a):
            if a is None:
                return None
            i = idx.reshape(idx.shape + (1,) * (a.dim() - 2)).expand(idx.shape + a.shape[2:])
            return a.gather(1, i)

        nm = None if self.n is None else t(self.nm) & valid
        return LocalData(
            t(self.x), t(self.n), t(self.pn), t(self.nn), valid, nm, t(self.y), self.scale
        )

    def cat(self, other: LocalData) -> LocalData:
        """These observations followed by ``other``'s (same batch), along N."""
        if (self.n is None) != (other.n is None):
            raise ShapeError(
                "`normals` must be given in every update or in none (the local posterior was "
                f"conditioned {'with' if self.n is not None else 'without'} normals)"
            )

        def c(a, b, dim=1):
            if a is None:
                return None
            if a.dim() != b.dim():  # per-point variances vs full covariances: make both full
                eye = torch.eye(self.x.shape[-1], dtype=a.dtype, device=a.device)
                a = a[..., None, None] * eye if a.dim() < b.dim() else a
                b = b[..., None, None] * eye if b.dim() < a.dim() else b
            return torch.cat([a, b], dim)

        return LocalData(
            c(self.x, other.x),
            c(self.n, other.n),
            c(self.pn, other.pn),
            c(self.nn, other.nn),
            c(self.m, other.m),
            c(self.nm, other.nm),
            c(self.y, other.y),
            self.scale,
            c(self.pv, other.pv),
            c(self.pg, other.pg),
        )


def prepare(
    points,
    normals,
    point_noise,
    normal_noise,
    mask,
    normal_mask,
    values,
    normal_scale,
    batch: torch.Size | None = None,
    shapes: tuple = (),
) -> tuple[torch.Size, LocalData]:
    """Check cheaply, broadcast everything to ``batch + (N, ...)`` and flatten the batch.

    Args:
        points: Observation sites `(..., N, d)`.
        normals: Unit normals `(..., N, d)` or None.
        point_noise: Value-noise variance, a float or `(..., N)`.
        normal_noise: Gradient noise, a float, `(..., N)` or `(..., N, d, d)`.
        mask: `(..., N)` bool or None.
        normal_mask: `(..., N)` bool or None.
        values: Observed values `(..., N)` or None (zeros).
        normal_scale: Gradient magnitude of a unit normal, float or `batch_shape`.
        batch: The batch shape to fit (an update); default the broadcast of the points'
            leading dims, ``shapes`` (the model's hyperparameter shapes) and the scale's.
        shapes: Further batch shapes to broadcast with.

    Returns:
        The batch shape and the flattened, checked observations (PSD-ness of full noise
        covariances is checked when the experts condition).
    """
    check_floating("points", points)
    check_min_dim("points", points, 2, "(..., N, d)")
    N, d = points.shape[-2:]
    if N == 0:
        raise ShapeError("`points` is empty: give at least one observation (N >= 1)")
    if d == 0:
        raise ShapeError(f"`points` must have d >= 1, got shape {tuple(points.shape)}")
    if batch is None:
        extra = [normal_scale.shape] if torch.is_tensor(normal_scale) else []
        batch = broadcast_shapes(points.shape[:-2], *shapes, *extra)
    elif broadcast_shapes(points.shape[:-2], batch) != batch:
        raise ShapeError(
            f"`points` of shape {tuple(points.shape)} does not fit the posterior's batch "
            f"shape {tuple(batch)}"
        )
    lead = batch + (N,)
    B = math.prod(batch)

    def flat(t, tail=()):
        return torch.broadcast_to(t, lead + tail).reshape((B, N) + tail)

    m = check_mask("mask", mask, points.shape[:-1], points)
    if not bool(torch.isfinite(points).logical_or(~m.unsqueeze(-1)).all()):
        raise InputDataError("`points` holds NaN or inf at unmasked entries")
    x = flat(points, (d,))
    m = flat(m)
    if normals is not None:
        check_floating("normals", normals)
        check_same_device_dtype("normals", normals, "points", points)
        if normals.shape != points.shape:
            raise ShapeError(
                f"`normals` must have the shape of `points` {tuple(points.shape)}, "
                f"got {tuple(normals.shape)}"
            )
        n = flat(normals, (d,))
        nm = flat(check_mask("normal_mask", normal_mask, points.shape[:-1], points))
    elif normal_mask is not None:
        raise ShapeError("`normal_mask` given without `normals`")
    else:
        n = nm = None
    pn = as_tensor("point_noise", point_noise, points)
    try:
        pn = flat(pn)
    except RuntimeError as exc:
        raise ShapeError(
            f"`point_noise` of shape {tuple(pn.shape)} does not broadcast to {tuple(lead)}"
        ) from exc
    nn = as_tensor("normal_noise", normal_noise, points)
    try:
        if nn.dim() >= 3 and nn.shape[-2:] == (d, d) and nn.shape[-3] in (1, N):
            nn = flat(nn, (d, d))
        else:
            nn = flat(nn)
    except RuntimeError as exc:
        raise ShapeError(
            f"`normal_noise` of shape {tuple(nn.shape)} does not broadcast to {tuple(lead)}"
        ) from exc
    if values is None:
        y = x.new_zeros(B, N)
    else:
        check_floating("values", values)
        check_same_device_dtype("values", values, "points", points)
        try:
            y = flat(values)
        except RuntimeError as exc:
            raise ShapeError(
                f"`values` of shape {tuple(values.shape)} does not fit {tuple(lead)}"
            ) from exc
    scale = as_tensor("normal_scale", normal_scale, points)
    try:
        scale = torch.broadcast_to(scale, batch).reshape(B)
    except RuntimeError as exc:
        raise ShapeError(
            f"`normal_scale` of shape {tuple(scale.shape)} does not fit the batch "
            f"shape {tuple(batch)}"
        ) from exc
    data = LocalData(x, n, pn, nn, m, nm, y, scale)
    validate(data)
    return batch, data


def validate(data: LocalData) -> None:
    """Value checks at condition time (the experts are conditioned later, on first use)."""
    m = data.m
    if not bool(torch.isfinite(data.y).logical_or(~m).all()):
        raise InputDataError("`values` holds NaN or inf at unmasked entries")
    for name, t in (("point_noise", data.pn), ("normal_noise", data.nn)):
        if not bool(torch.isfinite(t).all()) or (t.dim() == 2 and bool((t < 0).any())):
            raise InputDataError(f"`{name}` must be finite and >= 0")
    if data.nn.dim() == 4 and not torch.allclose(data.nn, data.nn.mT):
        raise InputDataError("`normal_noise` matrices must be symmetric")
    if data.n is None:
        return
    mg = data.nm & m
    if not bool(torch.isfinite(data.n).logical_or(~mg.unsqueeze(-1)).all()):
        raise InputDataError("`normals` holds NaN or inf at unmasked entries")
    length = torch.where(mg, data.n.detach().norm(dim=-1), 1.0)
    tol = NORMAL_TOL.get(data.x.dtype, 1e-3)
    bad = (length - 1.0).abs() > tol
    if bool(bad.any()):
        raise InputDataError(
            f"`normals` must be unit length (|n| - 1 within {tol:g}); {int(bad.sum())} are not "
            f"(e.g. |n| = {float(length[bad][0]):.4g}). Normalise them first"
        )
    if bool((data.scale.detach() <= 0).any()) or not bool(torch.isfinite(data.scale).all()):
        raise InputDataError("`normal_scale` must be finite and > 0")


def update_kwargs(kwargs: dict) -> dict:
    """``kwargs`` of an update completed with :meth:`LocalGPIS.condition`'s defaults."""
    allowed = {"point_noise", "normal_noise", "mask", "normal_mask", "values"}
    bad = set(kwargs) - allowed
    if bad:
        raise TypeError(f"unexpected keyword(s) {sorted(bad)}; expected some of {sorted(allowed)}")
    out = {
        "point_noise": 1e-4,
        "normal_noise": 1e-3,
        "mask": None,
        "normal_mask": None,
        "values": None,
        "normal_scale": 1.0,
    }
    out.update(kwargs)
    return out
