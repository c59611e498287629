"""Sensor models: stereo vision, laser and touch readings turned into GP observations.

Every builder returns an :class:`Observations` set: surface points with their *location*
covariance ``Sx`` `(..., N, d, d)`, a small value-noise floor, an expected outward normal per
point and (optionally) that normal as a gradient observation with its covariance. The
location covariance enters the GP as the paper's input noise (docs/model.md, after
McHutchon & Rasmussen): a point whose true location is ``x + e``, ``e ~ N(0, Sx)``, reads
``f(x + e) ~ f(x) + grad f(x)^T e``, so its value observation gets the extra variance

    ``grad f^T Sx grad f``

with ``grad f`` the expected gradient: ``normal_scale * n`` for the point's expected unit
normal ``n``, or the gradient a given potential predicts (:func:`input_noise_variance`,
:meth:`Observations.as_kwargs`). A stereo point is bad along its viewing ray and good across
it; since the surface it sees faces the camera, ``n`` is close to the ray and the point counts
for much less than a laser point, while an error that only slides a point along the surface
costs nothing.

Units: the normal covariance ``normal_noise`` is that of the *unit* normal (dimensionless); the
GP observes ``grad f = normal_scale * n``, so :meth:`Observations.as_kwargs` hands it the
gradient covariance ``normal_scale^2 * normal_noise``.

Bad input: NaN/inf at unmasked readings, points behind the camera, non-positive depths or
ranges, zero-length rays or normals raise :class:`~torch_gpis.errors.InputDataError` naming the
argument. Readings that are known to be missing (a laser ray with no return) are passed with
``mask=False``; their values are then ignored, NaN included.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch

from torch_gpis._validation import (
    check_floating,
    check_min_dim,
    check_same_device_dtype,
)
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.potential import Potential

_ZERO_LENGTH = 1e-12  # rays/normals shorter than this (relative to dtype eps) are rejected


@dataclass
class Observations:
    """A set of GP observations with per-point location uncertainty.

    All tensors share one batch shape ``(...)`` and ``N``. Entries with ``mask`` False are
    padding: their values are ignored (and may be NaN in the caller's raw data; they are zeroed
    here).

    Attributes:
        points: Surface points `(..., N, d)`.
        point_cov: Location covariance ``Sx`` `(..., N, d, d)`.
        point_noise: Value-noise variance apart from the location term, `(..., N)`.
        normals: Expected outward unit normals `(..., N, d)` (used for the input-noise term
            and, where ``normal_mask`` is True, observed as gradients).
        normal_noise: Covariance of the observed unit normal `(..., N, d, d)`.
        mask: `(..., N)` bool, True for real observations.
        normal_mask: `(..., N)` bool, True where the normal is a gradient observation.
        values: Observed values `(..., N)` (0 on the surface).
    """

    points: torch.Tensor
    point_cov: torch.Tensor
    point_noise: torch.Tensor
    normals: torch.Tensor
    normal_noise: torch.Tensor
    mask: torch.Tensor
    normal_mask: torch.Tensor
    values: torch.Tensor

    def __post_init__(self) -> None:
        check_floating("points", self.points)
        check_min_dim("points", self.points, 2, "(..., N, d)")
        lead, d = self.points.shape[:-1], self.points.shape[-1]
        expect = {
            "point_cov": lead + (d, d),
            "point_noise": lead,
            "normals": lead + (d,),
            "normal_noise": lead + (d, d),
            "mask": lead,
            "normal_mask": lead,
            "values": lead,
        }
        for name, shape in expect.items():
            t = getattr(self, name)
            if not isinstance(t, torch.Tensor) or t.shape != shape:
                got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t)
                raise ShapeError(f"`{name}` must have shape {tuple(shape)}, got {got}")
        for name in ("mask", "normal_mask"):
            if getattr(self, name).dtype != torch.bool:
                raise TypeError(f"`{name}` must be a bool tensor")
        for name in ("point_cov", "point_noise", "normals", "normal_noise", "values"):
            check_same_device_dtype(name, getattr(self, name), "points", self.points)

    @property
    def dim(self) -> int:
        """The dimension ``d``."""
        return self.points.shape[-1]

    @property
    def batch_shape(self) -> torch.Size:
        """The batch shape ``(...)``."""
        return self.points.shape[:-2]

    @property
    def num_observations(self) -> torch.Tensor:
        """Number of real points per batch member, `(...)` long."""
        return self.mask.sum(-1)

    def expand(self, batch_shape: torch.Size | tuple[int, ...]) -> Observations:
        """The same observations broadcast to ``batch_shape`` (a view where possible)."""
        batch_shape = torch.Size(batch_shape)
        n = self.points.shape[-2]

        def ex(t: torch.Tensor, trailing: int) -> torch.Tensor:
            return t.expand(batch_shape + (n,) + t.shape[t.dim() - trailing :])

        return Observations(
            points=ex(self.points, 1),
            point_cov=ex(self.point_cov, 2),
            point_noise=ex(self.point_noise, 0),
            normals=ex(self.normals, 1),
            normal_noise=ex(self.normal_noise, 2),
            mask=ex(self.mask, 0),
            normal_mask=ex(self.normal_mask, 0),
            values=ex(self.values, 0),
        )

    def without_normals(self) -> Observations:
        """A copy whose normals are used only for the input-noise term, not as gradients."""
        return replace(self, normal_mask=torch.zeros_like(self.normal_mask))

    def as_kwargs(
        self, normal_scale: float = 1.0, potential: Potential | None = None
    ) -> dict[str, torch.Tensor | float | None]:
        """Keyword arguments for ``GPIS.condition`` / ``Posterior.update``.

        ``point_noise`` becomes ``point_noise + g^T Sx g`` with the expected gradient ``g``
        (:func:`input_noise_variance`); the normal covariance is scaled to gradient units.

        Args:
            normal_scale: Gradient magnitude a unit normal implies (the potential's slope on
                the surface); must match the GP's ``normal_scale``.
            potential: If given, ``g`` is this potential's gradient at the points (e.g. the
                current posterior, for the usual fixed-point refinement of input noise);
                otherwise ``g = normal_scale * normals``.

        Returns:
            ``points``, ``normals`` (None when no normal is observed anywhere),
            ``point_noise`` `(..., N)`, ``normal_noise`` `(..., N, d, d)`, ``mask``,
            ``normal_mask``, ``values`` and ``normal_scale``.
        """
        if not (isinstance(normal_scale, (int, float)) and normal_scale > 0):
            raise InputDataError(f"`normal_scale` must be a float > 0, got {normal_scale!r}")
        if potential is None:
            g = normal_scale * self.normals
        else:
            g = potential.mean_and_grad(self.points)[1]
        noise = self.point_noise + input_noise_variance(self.point_cov, g)
        has_normals = bool(self.normal_mask.any())
        return {
            "points": self.points,
            "normals": self.normals if has_normals else None,
            "point_noise": noise,
            "normal_noise": normal_scale**2 * self.normal_noise,
            "mask": self.mask,
            "normal_mask": self.normal_mask if has_normals else None,
            "values": self.values,
            "normal_scale": float(normal_scale),
        }


def input_noise_variance(point_cov: torch.Tensor, gradient: torch.Tensor) -> torch.Tensor:
    """Value variance ``g^T Sx g`` that a location uncertainty ``Sx`` adds to ``f(x)``.

    First-order propagation of ``x + e``, ``e ~ N(0, Sx)``, through ``f``: exact for a locally
    linear potential, the paper's "multivariate noise in the input dimensions".

    Args:
        point_cov: Location covariances ``Sx`` `(..., N, d, d)`.
        gradient: Expected gradients ``g`` `(..., N, d)` (``normal_scale * n`` or a
            potential's predicted gradient).

    Returns:
        `(..., N)` variances.
    """
    check_floating("point_cov", point_cov)
    check_floating("gradient", gradient)
    if point_cov.shape[-2:] != (gradient.shape[-1],) * 2:
        raise ShapeError(
            f"`point_cov` must have shape (..., N, d, d) matching `gradient` (..., N, d); got "
            f"{tuple(point_cov.shape)} and {tuple(gradient.shape)}"
        )
    return torch.einsum("...i,...ij,...j->...", gradient, point_cov, gradient)


def _finite_where(name: str, t: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Check ``t`` is finite where ``mask`` holds; return it with masked entries zeroed."""
    m = mask.reshape(mask.shape + (1,) * (t.dim() - mask.dim()))
    bad = ~torch.isfinite(t) & m
    if bool(bad.any()):
        raise InputDataError(f"`{name}` holds NaN or inf at {int(bad.sum())} unmasked entries")
    return torch.where(m, t, torch.zeros((), dtype=t.dtype, device=t.device))


def _unit(name: str, v: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Normalise ``v`` `(..., N, d)`; zero-length vectors at unmasked entries are an error."""
    length = v.norm(dim=-1, keepdim=True)
    tiny = _ZERO_LENGTH + 100 * torch.finfo(v.dtype).tiny
    bad = (length[..., 0] <= tiny) & mask
    if bool(bad.any()):
        raise InputDataError(f"`{name}` has {int(bad.sum())} zero-length vector(s)")
    safe = torch.where(mask.unsqueeze(-1), v, torch.ones_like(v))
    return safe / safe.norm(dim=-1, keepdim=True)


def _std(name: str, value: float) -> float:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise InputDataError(f"`{name}` must be a finite float >= 0, got {value!r}")
    return float(value)


def _ray_cov(u: torch.Tensor, along_var: torch.Tensor, across_var: torch.Tensor) -> torch.Tensor:
    """``along u u^T + across (I - u u^T)`` for unit ``u`` `(..., N, d)`, variances `(..., N)`."""
    eye = torch.eye(u.shape[-1], dtype=u.dtype, device=u.device)
    uu = u.unsqueeze(-1) * u.unsqueeze(-2)
    return along_var[..., None, None] * uu + across_var[..., None, None] * (eye - uu)


def _build(points, point_cov, value_noise, normals, normal_std, with_normals, mask):
    lead, d = points.shape[:-1], points.shape[-1]
    eye = torch.eye(d, dtype=points.dtype, device=points.device)
    return Observations(
        points=points,
        point_cov=point_cov,
        point_noise=torch.full(lead, value_noise, dtype=points.dtype, device=points.device),
        normals=normals,
        normal_noise=(normal_std**2 * eye).expand(lead + (d, d)),
        mask=mask,
        normal_mask=mask if with_normals else torch.zeros_like(mask),
        values=torch.zeros(lead, dtype=points.dtype, device=points.device),
    )
