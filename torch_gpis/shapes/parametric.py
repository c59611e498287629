"""Parametric shape potentials (sphere, box, cylinder) and random shapes drawn from the GP prior.

Parametric potentials
---------------------
Each parametric shape builds a *smooth* signed-distance-like field ``s(x)`` (the signed distance
to first order near faces and round surfaces, rounded at edges and corners) and turns it into a
potential

    ``f(x) = 1 - exp(-s(x) / decay)``

which is ``0`` on the zero set of ``s``, negative inside, and tends to ``1`` far away. Its
gradient is ``exp(-s/decay) / decay * grad s``: its magnitude on the surface is ``1 / decay``
times ``|grad s|`` (``|grad s| = 1`` on faces and the sphere; see each class for the rounded
parts) and it decays with length ``decay`` outside, so with the default ``decay = 0.1`` m the
slope is 10 on the surface, 3.7 at 10 cm and 0.07 at 50 cm: useful for a reaching controller
across the workspace while ``f`` is 0.99 at 0.5 m. Inside, ``f`` falls like
``1 - exp(depth / decay)`` (about -1.7 at the centre of a 10 cm sphere with the default decay).

Smoothness and what it costs in geometry:

* ``s`` is C-infinity everywhere: corners and edges are rounded with a log-sum-exp smooth max of
  the face planes (scale ``rounding``), and the Euclidean norm on the axis of a sphere or a
  cylinder is replaced by ``sqrt(rho^2 + eps^2) - sqrt(r^2 + eps^2)`` with ``eps = 0.1 r``,
  which keeps the zero set at exactly ``rho = r`` and removes the singular Hessian at the
  centre (the gradient on the surface then has magnitude ``r / sqrt(r^2 + eps^2) = 0.995``).
* The log-sum-exp smooth max overestimates the max by at most ``rounding * ln K`` where ``K``
  planes are active, so the zero set is exact on faces (to ``~rounding * exp(-h / rounding)``),
  moves inward by ``rounding * ln 2`` per axis at an edge (``~0.98 rounding`` along the edge's
  diagonal) and by ``~1.9 rounding`` along a 3-D corner's diagonal; the gradient of ``s`` there
  shrinks to ``1/sqrt(2)`` (edge) and ``1/sqrt(3)`` (corner) and the Hessian of ``s`` is of
  order ``1 / rounding``. Far away, ``s`` is the largest plane distance (an L-infinity-like
  distance), not the Euclidean one.
* :meth:`signed_distance` and :meth:`sample_surface` use the *true* (sharp) geometry, so
  fingertip distances and sampled observations are exact.

Random shapes
-------------
:class:`RandomShape` draws functions from the GP prior ``GP(mean, s2 exp(-|r|^2 / (2 l^2)))``
with random Fourier features (Rahimi & Recht): ``D`` frequencies ``w ~ N(0, I / l^2)`` and phases
``b ~ U(0, 2 pi)`` give ``g(x) = sqrt(2 s2 / D) sum_k a_k cos(w_k . x + b_k)``, ``a_k ~ N(0, 1)``,
a Gaussian process whose covariance converges to the SE kernel as ``D`` grows. This is chosen
over conditioning a GP on random observations because it is independent of the GP code, costs
``O(M D)`` per query, and has exact analytic gradients and Hessians (needed by the controller
and by surface sampling); its only approximation is the finite ``D`` (default 1024, kernel error
``~1/sqrt(D)``). To guarantee an object inside the domain every sample is then conditioned
(pathwise, Matheron's rule: the forced values hold exactly and the result is a sample of the
GP posterior given them, up to the finite ``D``) on
``f(centre) = centre_value < 0`` (so the centre is always inside) and on ``f = 1`` at points
about one length scale apart on the domain boundary (so the object rarely reaches it); samples
whose negative region still touches the boundary are redrawn (bounded number of rounds).
"""

from __future__ import annotations

import math

import torch

from torch_gpis._validation import (
    as_tensor,
    broadcast_shapes,
    check_finite,
    check_floating,
    check_points,
    check_same_device_dtype,
)
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.potential import Potential

_CORE = 0.1  # eps / r of the smoothed norm on the axis of spheres and cylinders


def smooth_max(
    a: torch.Tensor,
    ga: torch.Tensor | None,
    ha: torch.Tensor | None,
    tau: torch.Tensor,
    order: int = 2,
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """Log-sum-exp smooth maximum of ``K`` functions, with its gradient and Hessian.

    ``s = tau * log(sum_k exp(a_k / tau))``; ``max_k a_k <= s <= max_k a_k + tau * ln K``.

    Args:
        a: Function values, `(..., M, K)`.
        ga: Their gradients, `(..., M, K, d)`.
        ha: Their Hessians, `(..., M, K, d, d)`, or ``None`` for affine functions.
        tau: Smoothing scale, broadcastable to `(..., M)`.
        order: 0: value only; 1: and gradient; 2: and Hessian (``None`` for what is skipped).

    Returns:
        ``s`` `(..., M)`, ``grad s`` `(..., M, d)`, ``Hess s`` `(..., M, d, d)`.

    """
    tau_k = tau.unsqueeze(-1)
    s = tau * torch.logsumexp(a / tau_k, dim=-1)
    if order == 0:
        return s, None, None
    w = torch.softmax(a / tau_k, dim=-1)  # (..., M, K)
    g = (w.unsqueeze(-1) * ga).sum(-2)
    if order == 1:
        return s, g, None
    outer = torch.einsum("...k,...ki,...kj->...ij", w, ga, ga) - g.unsqueeze(-1) * g.unsqueeze(-2)
    h = outer / tau_k.unsqueeze(-1)
    if ha is not None:
        h = h + (w[..., None, None] * ha).sum(-3)
    return s, g, h


def _yaw_matrix(yaw: torch.Tensor, d: int) -> torch.Tensor:
    """Rotation about the z axis (in-plane in 2-D), `(..., d, d)`."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    rot = torch.zeros(*yaw.shape, d, d, dtype=yaw.dtype, device=yaw.device)
    rot[..., 0, 0], rot[..., 0, 1], rot[..., 1, 0], rot[..., 1, 1] = c, -s, s, c
    if d == 3:
        rot[..., 2, 2] = 1.0
    return rot


def _smooth_norm(q: torch.Tensor, r: torch.Tensor, order: int = 2):
    """``sqrt(|q|^2 + eps^2) - sqrt(r^2 + eps^2)`` with gradient and Hessian; ``eps = _CORE r``.

    ``q`` `(..., M, k)`, ``r`` broadcastable to `(..., M)`.
    """
    eps2 = (_CORE * r) ** 2
    rho = torch.sqrt((q * q).sum(-1) + eps2)
    s = rho - torch.sqrt(r * r + eps2)
    if order == 0:
        return s, None, None
    g = q / rho.unsqueeze(-1)
    if order == 1:
        return s, g, None
    eye = torch.eye(q.shape[-1], dtype=q.dtype, device=q.device)
    h = (eye - g.unsqueeze(-1) * g.unsqueeze(-2)) / rho[..., None, None]
    return s, g, h


class ParametricShape(Potential):
    """Base of the parametric potentials: ``f = 1 - exp(-s / decay)`` of a smooth field ``s``.

    Subclasses implement :meth:`_local_field` (``s`` and its derivatives in the object frame)
    and :meth:`_local_sdf` (the true signed distance in that frame).

    Attributes:
        center: `(..., d)` object centres.
        yaw: `(...)` rotation about z (3-D) or in the plane (2-D), or ``None``.
        decay: Decay length of the potential outside the object (metres).
        batch_shape: The object batch shape ``(...)``.

    """

    def __init__(self, center: torch.Tensor, yaw, decay: float) -> None:
        check_floating("center", center)
        if center.dim() < 1:
            raise ShapeError(f"`center` must have shape (..., d), got {tuple(center.shape)}")
        check_finite("center", center)
        if not (isinstance(decay, (int, float)) and math.isfinite(decay) and decay > 0):
            raise InputDataError(f"`decay` must be a finite float > 0, got {decay!r}")
        self.center = center
        self.decay = float(decay)
        self.yaw = None
        if yaw is not None:
            if self.dim not in (2, 3):
                raise ShapeError(f"`yaw` needs d = 2 or 3, got d = {self.dim}")
            self.yaw = _param("yaw", yaw, center)
            check_finite("yaw", self.yaw)

    # -- geometry hooks ------------------------------------------------------------------------
    def _local_field(self, p: torch.Tensor, order: int):
        raise NotImplementedError

    def _local_sdf(self, p: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _local_surface(self, n: int, generator):
        raise NotImplementedError

    # -- frames ----------------------------------------------------------------------------------
    def _to_local(self, x: torch.Tensor) -> torch.Tensor:
        check_points("x", x, d=self.dim)
        check_same_device_dtype("x", x, "center", self.center)
        p = x - self.center.unsqueeze(-2)
        if self.yaw is not None:
            p = p @ _yaw_matrix(self.yaw, self.dim)  # R^T (x - c), row form
        return p

    def _grad_to_world(self, g: torch.Tensor) -> torch.Tensor:
        if self.yaw is None:
            return g
        return g @ _yaw_matrix(self.yaw, self.dim).transpose(-1, -2)

    def _hess_to_world(self, h: torch.Tensor) -> torch.Tensor:
        if self.yaw is None:
            return h
        rot = _yaw_matrix(self.yaw, self.dim).unsqueeze(-3)
        return rot @ h @ rot.transpose(-1, -2)

    # -- Potential interface -----------------------------------------------------------------
    def smooth_distance(self, x: torch.Tensor) -> torch.Tensor:
        """Return the smooth field ``s`` `(..., M)` whose zero set is the potential's surface."""
        return self._local_field(self._to_local(x), 0)[0]

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """Potential value `(..., M)` at query points `(..., M, d)`."""
        return 1.0 - torch.exp(-self.smooth_distance(x) / self.decay)

    def mean_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Value `(..., M)` and gradient `(..., M, d)` at query points `(..., M, d)`."""
        s, gs, _ = self._local_field(self._to_local(x), 1)
        e = torch.exp(-s / self.decay)
        return 1.0 - e, self._grad_to_world((e / self.decay).unsqueeze(-1) * gs)

    def mean_grad_hess(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Value `(..., M)`, gradient `(..., M, d)` and Hessian `(..., M, d, d)`."""
        s, gs, hs = self._local_field(self._to_local(x), 2)
        e = torch.exp(-s / self.decay)
        d1 = (e / self.decay)[..., None, None]
        h = d1 * (hs - gs.unsqueeze(-1) * gs.unsqueeze(-2) / self.decay)
        return (
            1.0 - e,
            self._grad_to_world(d1[..., 0] * gs),
            self._hess_to_world(h),
        )

    def signed_distance(self, x: torch.Tensor) -> torch.Tensor:
        """Exact Euclidean signed distance `(..., M)` to the true (sharp) surface.

        Negative inside. Queries `(..., M, d)` broadcast against the object batch shape.
        """
        return self._local_sdf(self._to_local(x))

    def sample_surface(
        self, n: int, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Points uniform by area on the true surface, with outward unit normals.

        Args:
            n: Number of points per object.
            generator: Optional generator on the parameters' device, for reproducibility.

        Returns:
            ``points`` and ``normals``, both `(..., n, d)` with ``(...)`` the batch shape.

        """
        if not isinstance(n, int) or n < 1:
            raise InputDataError(f"`n` must be a positive int, got {n!r}")
        p, nrm = self._local_surface(n, generator)
        if self.yaw is not None:
            rot_t = _yaw_matrix(self.yaw, self.dim).transpose(-1, -2)
            p, nrm = p @ rot_t, nrm @ rot_t
        return p + self.center.unsqueeze(-2), nrm

    @property
    def dim(self) -> int:
        """Input dimension ``d``."""
        return self.center.shape[-1]

    @property
    def batch_shape(self) -> torch.Size:
        """Object batch shape ``(...)``."""
        return self._batch_shape

    @property
    def dtype(self) -> torch.dtype:
        """Dtype of the parameters (the centre's)."""
        return self.center.dtype

    @property
    def device(self) -> torch.device:
        """Device of the parameters (the centre's)."""
        return self.center.device

    def _rand(self, *shape, generator):
        return torch.rand(
            *self._batch_shape,
            *shape,
            generator=generator,
            dtype=self.center.dtype,
            device=self.center.device,
        )

    def _randn(self, *shape, generator):
        return torch.randn(
            *self._batch_shape,
            *shape,
            generator=generator,
            dtype=self.center.dtype,
            device=self.center.device,
        )


def _param(name: str, value, like: torch.Tensor) -> torch.Tensor:
    """``value`` as a tensor on ``like``'s device/dtype; Python numbers are converted exactly."""
    return as_tensor(name, value, like=like, like_name="center")


def _positive_param(name: str, value, like: torch.Tensor) -> torch.Tensor:
    t = _param(name, value, like)
    if not bool(torch.isfinite(t).all()) or not bool((t > 0).all()):
        raise InputDataError(f"`{name}` must be finite and > 0 everywhere")
    return t


def _category(weights: torch.Tensor, n: int, generator) -> torch.Tensor:
    """``n`` draws per row from unnormalised ``weights`` `(..., K)` -> `(..., n)` long."""
    flat = weights.reshape(-1, weights.shape[-1])
    idx = torch.multinomial(flat, n, replacement=True, generator=generator)
    return idx.reshape(*weights.shape[:-1], n)


class Sphere(ParametricShape):
    """Ball (disk in 2-D, interval in 1-D) of any dimension.

    ``s`` is the smoothed norm ``sqrt(rho^2 + eps^2) - sqrt(r^2 + eps^2)``, ``eps = 0.1 r``: the
    zero set is exactly the sphere, ``|grad s| = 0.995`` on it, and ``s -> rho - r`` far away.

    Args:
        center: Centres `(..., d)`.
        radius: Radii `(...)` (or a float), broadcast with ``center.shape[:-1]``.
        decay: Decay length of ``f = 1 - exp(-s / decay)`` (metres).

    """

    def __init__(self, center: torch.Tensor, radius, decay: float = 0.1) -> None:
        super().__init__(center, None, decay)
        self.radius = _positive_param("radius", radius, center)
        self._batch_shape = broadcast_shapes(center.shape[:-1], self.radius.shape)

    def _local_field(self, p, order):
        return _smooth_norm(p, self.radius.unsqueeze(-1), order)

    def _local_sdf(self, p):
        return p.norm(dim=-1) - self.radius.unsqueeze(-1)

    def _local_surface(self, n, generator):
        u = self._randn(n, self.dim, generator=generator)
        u = u / u.norm(dim=-1, keepdim=True)
        return self.radius[..., None, None] * u, u


class Box(ParametricShape):
    """Axis-aligned (or yawed) box in any dimension with smoothly rounded edges and corners.

    ``s`` is the log-sum-exp smooth max of the ``2 d`` face-plane distances ``+-p_i - h_i``
    with scale ``rounding``; see the module notes for the geometric error this costs.

    Args:
        center: Centres `(..., d)`.
        half_extents: Half side lengths `(..., d)`.
        yaw: Optional rotation `(...)` about z (d = 3) or in the plane (d = 2), radians.
        rounding: Smooth-max scale in metres (float), default ``0.1 * min(half_extents)``.
        decay: Decay length of ``f = 1 - exp(-s / decay)`` (metres).

    """

    def __init__(
        self,
        center: torch.Tensor,
        half_extents: torch.Tensor,
        yaw=None,
        rounding: float | None = None,
        decay: float = 0.1,
    ) -> None:
        super().__init__(center, yaw, decay)
        self.half_extents = _positive_param("half_extents", half_extents, center)
        if self.half_extents.dim() < 1 or self.half_extents.shape[-1] != self.dim:
            raise ShapeError(
                f"`half_extents` must have shape (..., {self.dim}), got "
                f"{tuple(self.half_extents.shape)}"
            )
        shapes = [center.shape[:-1], self.half_extents.shape[:-1]]
        if self.yaw is not None:
            shapes.append(self.yaw.shape)
        self._batch_shape = broadcast_shapes(*shapes)
        if rounding is None:
            self.rounding = 0.1 * self.half_extents.min(-1).values
        else:
            self.rounding = _positive_param("rounding", rounding, center)

    def _local_field(self, p, order):
        h = self.half_extents.unsqueeze(-2)
        a = torch.cat([p - h, -p - h], dim=-1)  # (..., M, 2d)
        ga = None
        if order > 0:
            eye = torch.eye(self.dim, dtype=p.dtype, device=p.device)
            ga = torch.cat([eye, -eye], dim=0).expand(*a.shape, self.dim)  # (..., M, 2d, d)
        return smooth_max(a, ga, None, self.rounding.unsqueeze(-1), order)

    def _local_sdf(self, p):
        q = p.abs() - self.half_extents.unsqueeze(-2)
        outside = q.clamp(min=0).norm(dim=-1)
        return outside + q.max(-1).values.clamp(max=0)

    def _local_surface(self, n, generator):
        h = self.half_extents.expand(*self._batch_shape, self.dim)
        face_area = torch.prod(2 * h, dim=-1, keepdim=True) / (2 * h)  # (..., d)
        face = _category(torch.cat([face_area, face_area], -1), n, generator)  # (..., n)
        axis, sign = face % self.dim, 1.0 - 2.0 * (face // self.dim).to(h.dtype)
        p = (2 * self._rand(n, self.dim, generator=generator) - 1) * h.unsqueeze(-2)
        onehot = torch.nn.functional.one_hot(axis, self.dim).to(h.dtype)
        normals = onehot * sign.unsqueeze(-1)
        p = p * (1 - onehot) + normals * h.unsqueeze(-2)
        return p, normals


class Cylinder(ParametricShape):
    """Upright cylinder (axis along z, like a can on a table) with smoothly rounded rims.

    ``s`` is the log-sum-exp smooth max (scale ``rounding``) of the smoothed radial distance
    ``sqrt(rho^2 + eps^2) - sqrt(r^2 + eps^2)`` (``rho`` = distance to the axis, ``eps = 0.1
    r``) and the two cap planes ``+-z - half_height``.

    Args:
        center: Centres `(..., 3)`.
        radius: Radii `(...)`.
        half_height: Half heights `(...)`.
        yaw: Optional rotation `(...)` about z (irrelevant for the geometry, kept for symmetry
            with :class:`Box`).
        rounding: Smooth-max scale in metres, default ``0.1 * min(radius, half_height)``.
        decay: Decay length of ``f = 1 - exp(-s / decay)`` (metres).

    """

    def __init__(
        self,
        center: torch.Tensor,
        radius,
        half_height,
        yaw=None,
        rounding: float | None = None,
        decay: float = 0.1,
    ) -> None:
        super().__init__(center, yaw, decay)
        if self.dim != 3:
            raise ShapeError(f"`center` of a Cylinder must have shape (..., 3), got d={self.dim}")
        self.radius = _positive_param("radius", radius, center)
        self.half_height = _positive_param("half_height", half_height, center)
        shapes = [center.shape[:-1], self.radius.shape, self.half_height.shape]
        if self.yaw is not None:
            shapes.append(self.yaw.shape)
        self._batch_shape = broadcast_shapes(*shapes)
        if rounding is None:
            self.rounding = 0.1 * torch.minimum(self.radius, self.half_height)
        else:
            self.rounding = _positive_param("rounding", rounding, center)

    def _local_field(self, p, order):
        r, hh = self.radius.unsqueeze(-1), self.half_height.unsqueeze(-1)
        sr, gr, hr = _smooth_norm(p[..., :2], r, order)
        z = p[..., 2]
        a = torch.stack([sr, z - hh, -z - hh], dim=-1)
        tau = self.rounding.unsqueeze(-1)
        if order == 0:
            return smooth_max(a, None, None, tau, 0)
        zeros = torch.zeros_like(z)
        g_rad = torch.cat([gr, zeros.unsqueeze(-1)], -1)
        ez = torch.stack([zeros, zeros, torch.ones_like(z)], -1)
        ga = torch.stack([g_rad, ez, -ez], dim=-2)  # (..., M, 3, 3)
        ha = None
        if order == 2:
            ha = torch.zeros(*a.shape, 3, 3, dtype=p.dtype, device=p.device)
            ha[..., 0, :2, :2] = hr
        return smooth_max(a, ga, ha, tau, order)

    def _local_sdf(self, p):
        q = torch.stack(
            [
                p[..., :2].norm(dim=-1) - self.radius.unsqueeze(-1),
                p[..., 2].abs() - self.half_height.unsqueeze(-1),
            ],
            dim=-1,
        )
        return q.clamp(min=0).norm(dim=-1) + q.max(-1).values.clamp(max=0)

    def _local_surface(self, n, generator):
        r = self.radius.expand(self._batch_shape)
        hh = self.half_height.expand(self._batch_shape)
        side, cap = 4 * math.pi * r * hh, math.pi * r * r
        part = _category(torch.stack([side, cap, cap], -1), n, generator)  # (..., n)
        theta = 2 * math.pi * self._rand(n, generator=generator)
        u = self._rand(n, 2, generator=generator)
        rr, hh_ = r.unsqueeze(-1), hh.unsqueeze(-1)
        rad = torch.where(part == 0, rr, rr * torch.sqrt(u[..., 0]))
        zc = torch.where(part == 1, hh_, -hh_)
        z = torch.where(part == 0, (2 * u[..., 1] - 1) * hh_, zc)
        c, s = torch.cos(theta), torch.sin(theta)
        pts = torch.stack([rad * c, rad * s, z], -1)
        on_side = (part == 0).to(r.dtype)
        nz = torch.where(part == 1, 1.0, -1.0).to(r.dtype) * (1 - on_side)
        normals = torch.stack([on_side * c, on_side * s, nz], -1)
        return pts, normals
