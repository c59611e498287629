"""Stereo vision: a rectified camera pair's triangulated points, bad along the ray.

The location covariance of a triangulated point grows with the square of its depth along the
viewing ray and stays small across it; it enters the GP as input noise
(:mod:`torch_gpis.sensing.observations`).
"""

from __future__ import annotations

from dataclasses import dataclass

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
    _ZERO_LENGTH,
    Observations,
    _build,
    _finite_where,
    _std,
    _unit,
)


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
