"""Touch: pad contacts as surface points with normals (gradient observations)."""

from __future__ import annotations

import torch

from torch_gpis._validation import (
    check_floating,
    check_mask,
    check_min_dim,
    check_same_device_dtype,
)
from torch_gpis.errors import ShapeError
from torch_gpis.sensing.observations import (
    Observations,
    _build,
    _finite_where,
    _std,
    _unit,
)


def tactile(
    points: torch.Tensor,
    normals: torch.Tensor,
    point_std: float = 1e-3,
    normal_std: float = 0.05,
    value_noise: float = 1e-6,
    mask: torch.Tensor | None = None,
) -> Observations:
    """Observations from contacts: contact point and contact normal, both precise (any ``d``).

    Args:
        points: Contact points `(..., N, d)` (from the hand's kinematics).
        normals: Object's outward normals at the contacts `(..., N, d)` (the negated sensor
            normal, the paper's Fig. 3); normalised here, zero length is an error.
        point_std: Isotropic contact-location noise (metres).
        normal_std: Standard deviation of each component of the unit normal.
        value_noise: Value-noise floor (variance) apart from the location term.
        mask: `(..., N)` bool, False for fingers without contact (ignored, NaN allowed).

    Returns:
        The :class:`Observations`.
    """
    check_floating("points", points)
    check_floating("normals", normals)
    check_min_dim("points", points, 2, "(..., N, d)")
    check_same_device_dtype("normals", normals, "points", points)
    if normals.shape != points.shape:
        raise ShapeError(
            f"`normals` must have the shape of `points` {tuple(points.shape)}, "
            f"got {tuple(normals.shape)}"
        )
    lead, d = points.shape[:-1], points.shape[-1]
    m = check_mask("mask", mask, lead, points)
    points = _finite_where("points", points, m)
    n = _unit("normals", _finite_where("normals", normals, m), m)
    eye = torch.eye(d, dtype=points.dtype, device=points.device)
    cov = (_std("point_std", point_std) ** 2 * eye).expand(lead + (d, d))
    return _build(
        points, cov, _std("value_noise", value_noise), n, _std("normal_std", normal_std), True, m
    )
