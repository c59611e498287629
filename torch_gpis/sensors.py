"""Sensor models: stereo vision, laser and touch readings turned into GP observations.

Every builder returns an :class:`Observations` set: surface points with their *location*
covariance ``Sx`` `(..., N, d, d)`, a small value-noise floor, an expected outward normal per
point and (optionally) that normal as a gradient observation with its covariance. The
location covariance enters the GP as the paper's input noise (DESIGN.md section 1, after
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
    broadcast_shapes,
    check_floating,
    check_mask,
    check_min_dim,
    check_same_device_dtype,
)
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.potential import Potential

__all__ = [
    "Observations",
    "StereoCamera",
    "fuse",
    "input_noise_variance",
    "laser",
    "stack",
    "stereo",
    "tactile",
]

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


# ------------------------------------------------------------------------------------------------
# validation helpers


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


# ------------------------------------------------------------------------------------------------
# stereo vision


@dataclass
class StereoCamera:
    """A rectified stereo pair: left camera pose, intrinsics and matching noise.

    Camera frame: x right, y down, z forward (optical axis); pixel coordinates ``(u, v)`` are
    relative to the principal point. A point at camera coordinates ``(X, Y, Z)`` has
    ``u = f X / Z``, ``v = f Y / Z`` and disparity ``delta = f b / Z``. Defaults approximate a
    Bumblebee-class camera (12 cm baseline, 800 px focal length, sub-pixel matching).

    Attributes:
        position: Left camera centre in the world, `(..., 3)`.
        rotation: Camera-to-world rotation `(..., 3, 3)` (columns: camera x, y, z axes).
        focal_length: Focal length in pixels.
        baseline: Baseline in metres.
        disparity_std: Disparity (matching) noise in pixels.
        pixel_std: Image-position noise in pixels.
    """

    position: torch.Tensor
    rotation: torch.Tensor
    focal_length: float = 800.0
    baseline: float = 0.12
    disparity_std: float = 0.5
    pixel_std: float = 0.5

    def __post_init__(self) -> None:
        check_floating("position", self.position)
        check_floating("rotation", self.rotation)
        if self.position.shape[-1:] != (3,):
            raise ShapeError(
                f"`position` must have shape (..., 3), got {tuple(self.position.shape)}"
            )
        if self.rotation.shape[-2:] != (3, 3):
            raise ShapeError(
                f"`rotation` must have shape (..., 3, 3), got {tuple(self.rotation.shape)}"
            )
        check_same_device_dtype("rotation", self.rotation, "position", self.position)
        for name in ("position", "rotation"):
            _finite_where(
                name,
                getattr(self, name),
                torch.ones((), dtype=torch.bool, device=self.position.device),
            )
        eye = torch.eye(3, dtype=self.rotation.dtype, device=self.rotation.device)
        err = (self.rotation.mT @ self.rotation - eye).abs().amax()
        if float(err) > 1e-4 or bool((torch.linalg.det(self.rotation) < 0).any()):
            raise InputDataError("`rotation` must be a proper rotation matrix (R^T R = I, det 1)")
        for name in ("focal_length", "baseline"):
            if _std(name, getattr(self, name)) <= 0:
                raise InputDataError(f"`{name}` must be > 0")
        _std("disparity_std", self.disparity_std)
        _std("pixel_std", self.pixel_std)

    @classmethod
    def look_at(
        cls, eye: torch.Tensor, target: torch.Tensor, up: torch.Tensor | None = None, **kwargs
    ) -> StereoCamera:
        """A camera at ``eye`` `(..., 3)` looking at ``target`` `(..., 3)`.

        ``up`` `(3,)` is the world's up direction (default +z); camera y points away from it.
        Extra keyword arguments are the intrinsics and noise of :class:`StereoCamera`.
        """
        z = target - eye
        if up is None:
            up = torch.tensor([0.0, 0.0, 1.0], dtype=eye.dtype, device=eye.device)
        if bool((z.norm(dim=-1) <= _ZERO_LENGTH).any()):
            raise InputDataError("`target` must differ from `eye`")
        z = z / z.norm(dim=-1, keepdim=True)
        x = torch.linalg.cross(z, up.expand_as(z))
        if bool((x.norm(dim=-1) < 1e-9).any()):
            raise InputDataError("`up` is parallel to the viewing direction; choose another `up`")
        x = x / x.norm(dim=-1, keepdim=True)
        y = torch.linalg.cross(z, x)
        return cls(position=eye, rotation=torch.stack([x, y, z], dim=-1), **kwargs)

    def to_camera(self, points: torch.Tensor) -> torch.Tensor:
        """World points `(..., N, 3)` in camera coordinates `(..., N, 3)`."""
        return (points - self.position.unsqueeze(-2)) @ self.rotation

    def project(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixel coordinates `(..., N, 2)` and disparities `(..., N)` of world points."""
        p = self.to_camera(points)
        z = p[..., 2:]
        return self.focal_length * p[..., :2] / z, self.focal_length * self.baseline / z[..., 0]

    def triangulate(self, uv: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
        """World points `(..., N, 3)` from pixel coordinates `(..., N, 2)` and disparities."""
        check_floating("uv", uv)
        check_floating("disparity", disparity)
        if bool((disparity <= 0).any()):
            raise InputDataError("`disparity` must be > 0 (a point in front of the camera)")
        scale = (self.baseline / disparity).unsqueeze(-1)
        p = torch.cat([uv * scale, self.focal_length * scale], dim=-1)
        return p @ self.rotation.mT + self.position.unsqueeze(-2)

    def point_covariance(self, points: torch.Tensor) -> torch.Tensor:
        """First-order triangulation covariance `(..., N, 3, 3)` of world points.

        From ``X = b u / delta``, ``Y = b v / delta``, ``Z = f b / delta``: pixel noise moves the
        point across the ray by ``(Z / f) pixel_std`` in the image-plane directions; disparity
        noise moves it *along the ray* ``P = (X, Y, Z)`` by ``|P| Z disparity_std / (f b)``,
        which grows with the square of the depth.
        """
        p = self.to_camera(points)
        z = p[..., 2]
        lateral = (z / self.focal_length * self.pixel_std) ** 2
        eye_xy = torch.diag(torch.tensor([1.0, 1.0, 0.0], dtype=p.dtype, device=p.device))
        pp = p.unsqueeze(-1) * p.unsqueeze(-2)
        depth = (self.disparity_std * z / (self.focal_length * self.baseline)) ** 2
        cov_cam = lateral[..., None, None] * eye_xy + depth[..., None, None] * pp
        rot = self.rotation.unsqueeze(-3)
        return rot @ cov_cam @ rot.mT


def stereo(
    points: torch.Tensor,
    camera: StereoCamera,
    with_normals: bool = False,
    normal_std: float = 0.7,
    value_noise: float = 1e-6,
    mask: torch.Tensor | None = None,
) -> Observations:
    """Observations from stereo-triangulated surface points.

    The location covariance is :meth:`StereoCamera.point_covariance` (much larger along the
    viewing ray than across it, growing with depth). The expected normal is the direction back
    to the camera (the surface seen must face it); as a gradient observation it is only a hint,
    hence the large isotropic ``normal_std``.

    Args:
        points: Triangulated world points `(..., N, 3)` (e.g. from
            :meth:`StereoCamera.triangulate`).
        camera: The :class:`StereoCamera`; its batch shape broadcasts with the points'.
        with_normals: Observe the viewing-direction normals as gradients.
        normal_std: Standard deviation of each component of that unit normal.
        value_noise: Value-noise floor (variance) apart from the location term.
        mask: `(..., N)` bool, False for missing readings (ignored, NaN allowed).

    Returns:
        The :class:`Observations`.

    Raises:
        InputDataError: NaN/inf at unmasked points, or points not in front of the camera.
    """
    check_floating("points", points)
    check_min_dim("points", points, 2, "(..., N, 3)")
    if points.shape[-1] != 3:
        raise ShapeError(f"`points` must have shape (..., N, 3), got {tuple(points.shape)}")
    check_same_device_dtype("points", points, "camera.position", camera.position)
    lead = broadcast_shapes(points.shape[:-1], camera.position.shape[:-1] + (1,))
    points = points.expand(lead + (3,))
    m = check_mask("mask", mask, lead, points)
    points = _finite_where("points", points, m)
    depth = camera.to_camera(points)[..., 2]
    behind = (depth <= 0) & m
    if bool(behind.any()):
        raise InputDataError(
            f"`points` has {int(behind.sum())} point(s) at or behind the camera's image plane"
        )
    # Masked entries sit at the origin; give them a harmless placement in front of the camera.
    front = camera.position.unsqueeze(-2) + camera.rotation[..., :, 2].unsqueeze(-2)
    points = torch.where(m.unsqueeze(-1), points, front.expand_as(points))
    normals = _unit("camera.position - points", camera.position.unsqueeze(-2) - points, m)
    cov = camera.point_covariance(points)
    return _build(
        points,
        cov,
        _std("value_noise", value_noise),
        normals,
        _std("normal_std", normal_std),
        with_normals,
        m,
    )


# ------------------------------------------------------------------------------------------------
# laser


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


# ------------------------------------------------------------------------------------------------
# touch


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


# ------------------------------------------------------------------------------------------------
# fusion

_FIELDS = (
    "points",
    "point_cov",
    "point_noise",
    "normals",
    "normal_noise",
    "mask",
    "normal_mask",
    "values",
)


def fuse(*observation_sets: Observations, compact: bool = False) -> Observations:
    """Fuse observation sets from several sensors into one set (concatenated along ``N``).

    Batch shapes broadcast (e.g. one camera's set shared by every object, or a ``(B,)`` set of
    touches). The GP sees one joint Gaussian, so ``gp.condition(**fuse(a, b).as_kwargs())``
    equals conditioning on ``a`` and then ``post.update(**b.as_kwargs())``.

    Args:
        *observation_sets: Two or more :class:`Observations` of the same ``d``, dtype, device.
        compact: Move each batch member's real observations to the front and drop the columns
            that are padding in every batch member (fewer rows for the GP to factorise).

    Returns:
        The fused :class:`Observations`.
    """
    if not observation_sets:
        raise ValueError("`fuse` needs at least one Observations set")
    for i, o in enumerate(observation_sets):
        if not isinstance(o, Observations):
            raise TypeError(f"argument {i} of `fuse` must be Observations, got {type(o)!r}")
        if o.dim != observation_sets[0].dim:
            raise ShapeError(
                f"argument {i} of `fuse` has d={o.dim}, expected {observation_sets[0].dim}"
            )
        check_same_device_dtype(f"argument {i}", o.points, "argument 0", observation_sets[0].points)
    try:
        batch = broadcast_shapes(*(o.batch_shape for o in observation_sets))
    except ShapeError as exc:
        shapes = [tuple(o.batch_shape) for o in observation_sets]
        raise ShapeError(
            f"observation sets have batch shapes {shapes} that do not broadcast"
        ) from exc
    sets = [o.expand(batch) for o in observation_sets]
    fused = Observations(
        **{f: torch.cat([getattr(o, f) for o in sets], dim=len(batch)) for f in _FIELDS}
    )
    return _compact(fused) if compact else fused


def _compact(obs: Observations) -> Observations:
    """Stable-sort real observations to the front and trim all-padding columns."""
    nb = len(obs.batch_shape)
    order = torch.sort((~obs.mask).to(torch.int8), dim=-1, stable=True).indices
    keep = int(obs.num_observations.max()) if obs.mask.numel() else 0
    order = order[..., : max(keep, 1)]
    out = {}
    for f in _FIELDS:
        t = getattr(obs, f)
        idx = order.reshape(order.shape + (1,) * (t.dim() - nb - 1)).expand(
            order.shape + t.shape[nb + 1 :]
        )
        out[f] = torch.gather(t, nb, idx)
    return Observations(**out)


def stack(observation_sets: list[Observations]) -> Observations:
    """Stack per-object sets with different ``N`` into one batch `(B, N_max, ...)`, padded.

    Each set must be unbatched (its points `(N_b, d)`). Padding has ``mask`` False, the
    expected normal ``e_1`` and unit covariances, so it is harmless wherever it goes.

    Args:
        observation_sets: ``B`` unbatched :class:`Observations` of the same ``d``.

    Returns:
        One :class:`Observations` with batch shape ``(B,)``.
    """
    if not observation_sets:
        raise ValueError("`stack` needs at least one Observations set")
    for i, o in enumerate(observation_sets):
        if o.points.dim() != 2:
            raise ShapeError(
                f"set {i} of `stack` must be unbatched (N, d), got {tuple(o.points.shape)}"
            )
    n_max = max(o.points.shape[0] for o in observation_sets)
    d = observation_sets[0].dim
    like = observation_sets[0].points
    eye = torch.eye(d, dtype=like.dtype, device=like.device)
    pad_value = {
        "points": torch.zeros(d, dtype=like.dtype, device=like.device),
        "point_cov": eye,
        "point_noise": torch.ones((), dtype=like.dtype, device=like.device),
        "normals": eye[0],
        "normal_noise": eye,
        "mask": torch.zeros((), dtype=torch.bool, device=like.device),
        "normal_mask": torch.zeros((), dtype=torch.bool, device=like.device),
        "values": torch.zeros((), dtype=like.dtype, device=like.device),
    }
    out = {}
    for f in _FIELDS:
        rows = []
        for o in observation_sets:
            t = getattr(o, f)
            pad = pad_value[f].expand((n_max - t.shape[0],) + t.shape[1:])
            rows.append(torch.cat([t, pad], dim=0))
        out[f] = torch.stack(rows)
    return Observations(**out)
