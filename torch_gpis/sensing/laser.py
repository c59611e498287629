"""Laser range readings: points accurate along and across the beam, optional normals."""

from __future__ import annotations

import torch

from torch_gpis._validation import (
    broadcast_shapes,
    check_floating,
    check_mask,
    check_min_dim,
    check_same_device_dtype,
)
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.sensing.observations import (
    Observations,
    _build,
    _finite_where,
    _ray_cov,
    _std,
    _unit,
)


def laser(
    origins: torch.Tensor,
    directions: torch.Tensor,
    ranges: torch.Tensor,
    range_std: float = 5e-4,
    angular_std: float = 2e-4,
    with_normals: bool = True,
    normal_std: float = 0.3,
    value_noise: float = 1e-6,
    mask: torch.Tensor | None = None,
) -> Observations:
    """Observations from laser returns along known rays (any ``d >= 2``).

    The point is ``origin + range * u`` with ``u`` the unit ray direction; its location
    covariance is ``range_std^2 u u^T + (range angular_std)^2 (I - u u^T)``. The expected
    normal is ``-u`` (the surface faces the scanner), observed with moderate uncertainty.

    Args:
        origins: Ray origins `(..., N, d)` or one origin per batch `(..., 1, d)`.
        directions: Ray directions `(..., N, d)` (normalised here; zero length is an error).
        ranges: Measured ranges `(..., N)`, > 0 (metres).
        range_std: Range noise (metres).
        angular_std: Beam pointing noise (radians).
        with_normals: Observe ``-u`` as the gradient direction.
        normal_std: Standard deviation of each component of that unit normal.
        value_noise: Value-noise floor (variance) apart from the location term.
        mask: `(..., N)` bool, False for rays without a return (ignored, NaN allowed).

    Returns:
        The :class:`Observations`.
    """
    for name, t in (("origins", origins), ("directions", directions), ("ranges", ranges)):
        check_floating(name, t)
    check_min_dim("directions", directions, 2, "(..., N, d)")
    check_same_device_dtype("origins", origins, "directions", directions)
    check_same_device_dtype("ranges", ranges, "directions", directions)
    try:
        lead = broadcast_shapes(origins.shape[:-1], directions.shape[:-1], ranges.shape)
    except ShapeError as exc:
        raise ShapeError(
            f"`origins` {tuple(origins.shape)}, `directions` {tuple(directions.shape)} and "
            f"`ranges` {tuple(ranges.shape)} do not broadcast to (..., N, d) / (..., N)"
        ) from exc
    d = directions.shape[-1]
    if origins.shape[-1] != d:
        raise ShapeError(f"`origins` must have last dimension {d}, got {tuple(origins.shape)}")
    m = check_mask("mask", mask, lead, directions)
    o = _finite_where("origins", origins.expand(lead + (d,)), m)
    u = _unit("directions", _finite_where("directions", directions.expand(lead + (d,)), m), m)
    r = _finite_where("ranges", ranges.expand(lead), m)
    if bool(((r <= 0) & m).any()):
        raise InputDataError(f"`ranges` must be > 0 at unmasked entries, got min {float(r.min())}")
    points = o + r.unsqueeze(-1) * u
    cov = _ray_cov(
        u,
        torch.full_like(r, _std("range_std", range_std) ** 2),
        (r * _std("angular_std", angular_std)) ** 2,
    )
    return _build(
        points,
        cov,
        _std("value_noise", value_noise),
        -u,
        _std("normal_std", normal_std),
        with_normals,
        m,
    )
