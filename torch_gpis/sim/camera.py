"""Simulated stereo camera: depth and segmentation rendered by PyBullet, points with stereo noise.

The camera is the left eye of a rectified stereo pair (:class:`torch_gpis.sensing.StereoCamera`:
x right, y down, z forward; pixel coordinates relative to the principal point). PyBullet's CPU
renderer (``ER_TINY_RENDERER``, the only one available in DIRECT mode) draws a depth buffer and a
segmentation mask with the same intrinsics (a symmetric pinhole, vertical field of view
``2 atan(H / 2 f)``). The object's pixels are back-projected to exact surface points; stereo
noise is then applied where a stereo matcher makes it: each pixel's disparity ``f b / Z`` gets
Gaussian noise of ``disparity_std`` pixels and its image position ``pixel_std`` pixels, and the
point is re-triangulated (:meth:`StereoCamera.triangulate`). The depth error therefore grows
with ``Z^2`` along the viewing ray, as a Bumblebee's does, while the lateral error stays small.

Default pose: 1.25 m in front of the robot and to its left, 0.6 m above the table, looking at
the middle of the reachable region (about 0.9 m away; it sees the object's top and the two
sides facing it). Default intrinsics: 320 x 240 pixels, ``f = 400`` px (a 33 degree vertical
field of view, half a Bumblebee's 640 x 480 / 800 px so that the CPU renderer stays fast),
12 cm baseline.

Depth buffer to metric depth (OpenGL perspective): ``Z = far near / (far - (far - near) d)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pybullet as pb
import torch

from torch_gpis.errors import InputDataError
from torch_gpis.sensing import Observations, StereoCamera, stereo
from torch_gpis.sim.scene import Scene


@dataclass
class CameraConfig:
    """Pose, intrinsics and noise of the simulated stereo camera.

    Attributes:
        eye: Camera centre (world, metres).
        target: Point looked at (world, metres).
        width, height: Image size in pixels.
        focal_length: Focal length in pixels.
        baseline: Stereo baseline (metres).
        disparity_std: Disparity matching noise (pixels).
        pixel_std: Image position noise (pixels).
        near, far: Clipping planes (metres).
        max_points: Object points kept per image (an even subsample), or 0 for all.
    """

    eye: tuple[float, float, float] = (1.25, 0.55, 0.6)
    target: tuple[float, float, float] = (0.55, 0.0, 0.05)
    width: int = 320
    height: int = 240
    focal_length: float = 400.0
    baseline: float = 0.12
    disparity_std: float = 0.15
    pixel_std: float = 0.5
    near: float = 0.1
    far: float = 3.0
    max_points: int = 150

    def stereo_camera(
        self, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
    ) -> StereoCamera:
        """The matching :class:`~torch_gpis.sensing.StereoCamera` (sensor model), on ``device``."""
        return StereoCamera.look_at(
            torch.tensor(self.eye, dtype=dtype, device=device),
            torch.tensor(self.target, dtype=dtype, device=device),
            focal_length=self.focal_length,
            baseline=self.baseline,
            disparity_std=self.disparity_std,
            pixel_std=self.pixel_std,
        )


@dataclass
class Frame:
    """One rendered image.

    Attributes:
        rgb: `(H, W, 3)` uint8 colour image.
        depth: `(H, W)` metric depth along the optical axis (metres).
        segmentation: `(H, W)` body id per pixel (-1 for background).
    """

    rgb: np.ndarray
    depth: np.ndarray
    segmentation: np.ndarray


def render(scene: Scene, config: CameraConfig | None = None) -> Frame:
    """Render colour, depth and segmentation of ``scene`` with the CPU renderer."""
    cfg = config if config is not None else CameraConfig()
    fov = math.degrees(2 * math.atan(cfg.height / (2 * cfg.focal_length)))
    view = pb.computeViewMatrix(cfg.eye, cfg.target, [0, 0, 1], physicsClientId=scene.client)
    proj = pb.computeProjectionMatrixFOV(fov, cfg.width / cfg.height, cfg.near, cfg.far,
                                         physicsClientId=scene.client)  # fmt: skip
    _, _, rgb, depth, seg = pb.getCameraImage(
        cfg.width, cfg.height, view, proj, renderer=pb.ER_TINY_RENDERER,
        physicsClientId=scene.client,
    )  # fmt: skip
    rgb = np.asarray(rgb, dtype=np.uint8).reshape(cfg.height, cfg.width, 4)[..., :3]
    d = np.asarray(depth, dtype=np.float64).reshape(cfg.height, cfg.width)
    z = cfg.far * cfg.near / (cfg.far - (cfg.far - cfg.near) * d)
    seg = np.asarray(seg, dtype=np.int64).reshape(cfg.height, cfg.width)
    return Frame(rgb=rgb, depth=z, segmentation=seg)


def object_points(
    frame: Frame,
    body: int,
    config: CameraConfig | None = None,
    generator: torch.Generator | None = None,
    noise: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Stereo-triangulated points of one body's pixels, with surface normals from the depth image.

    Args:
        frame: A rendered :class:`Frame`.
        body: PyBullet body id whose pixels to use (the segmentation label).
        config: The camera that rendered ``frame``.
        generator: Random generator for the stereo noise (and the subsample).
        noise: Add stereo noise (else exact back-projection).

    Returns:
        ``points`` `(N, 3)` and ``normals`` `(N, 3)` (world frame, float64). The normals are
        estimated from the *noisy* depth image by the cross product of the neighbouring pixels'
        points (a stereo system's normals, not ground truth), oriented towards the camera.

    Raises:
        InputDataError: The body covers fewer than 10 pixels (not seen).
    """
    cfg = config if config is not None else CameraConfig()
    cam = cfg.stereo_camera()
    h, w = frame.depth.shape
    mask = frame.segmentation == body
    if int(mask.sum()) < 10:
        raise InputDataError(f"the camera sees only {int(mask.sum())} pixel(s) of body {body}")
    # Normals from central differences of the noisy points over +-k pixels; k = 2 averages
    # enough noise for a usable normal, and the fit adds back the k-pixel rim it loses.
    k = 2
    # Only the object's bounding box, k pixels wider, is triangulated: every stencil of an
    # object pixel lies in it, so the points and normals are those of the whole image (the
    # noise is still drawn for the whole image: the same draws for every crop).
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    r0, r1 = max(int(rows[0]) - k, 0), min(int(rows[-1]) + k + 1, h)
    c0, c1 = max(int(cols[0]) - k, 0), min(int(cols[-1]) + k + 1, w)
    jj, ii = np.meshgrid(np.arange(c0, c1), np.arange(r0, r1))
    uv = torch.tensor(
        np.stack([jj + 0.5 - w / 2, ii + 0.5 - h / 2], -1), dtype=torch.float64
    )  # (h', w', 2)
    z = torch.tensor(frame.depth[r0:r1, c0:c1], dtype=torch.float64)
    disparity = cfg.focal_length * cfg.baseline / z
    if noise:
        duv = torch.randn((h, w, 2), generator=generator, dtype=uv.dtype)[r0:r1, c0:c1]
        uv = uv + cfg.pixel_std * duv
        dd = torch.randn((h, w), generator=generator, dtype=disparity.dtype)[r0:r1, c0:c1]
        disparity = disparity + cfg.disparity_std * dd
    disparity = disparity.clamp_min(1e-3)
    mask = mask[r0:r1, c0:c1]
    h, w = mask.shape
    pts = cam.triangulate(uv.reshape(1, -1, 2), disparity.reshape(1, -1))[0].reshape(h, w, 3)
    du = torch.zeros_like(pts)
    dv = torch.zeros_like(pts)
    du[:, k:-k] = pts[:, 2 * k :] - pts[:, : -2 * k]
    dv[k:-k] = pts[2 * k :] - pts[: -2 * k]
    nrm = torch.linalg.cross(dv, du)
    to_cam = torch.tensor(cfg.eye, dtype=torch.float64) - pts
    nrm = torch.where(((nrm * to_cam).sum(-1, keepdim=True) < 0), -nrm, nrm)
    m = torch.tensor(mask)
    # Keep pixels whose stencil lies on the object (no normals across silhouettes).
    inner = m.clone()
    inner[:k] = inner[-k:] = False
    inner[:, :k] = inner[:, -k:] = False
    inner[k:-k] &= m[2 * k :] & m[: -2 * k]
    inner[:, k:-k] &= m[:, 2 * k :] & m[:, : -2 * k]
    good = inner & (nrm.norm(dim=-1) > 1e-9)
    if int(good.sum()) < 10:
        good = m & (nrm.norm(dim=-1) > 1e-9)
    if int(good.sum()) < 1:
        raise InputDataError(f"no usable pixels of body {body}")
    p, n = pts[good], nrm[good]
    n = n / n.norm(dim=-1, keepdim=True)
    if cfg.max_points and p.shape[0] > cfg.max_points:
        idx = torch.randperm(p.shape[0], generator=generator)[: cfg.max_points].sort().values
        p, n = p[idx], n[idx]
    return p, n


def observe(
    scene: Scene,
    config: CameraConfig | None = None,
    generator: torch.Generator | None = None,
    normal_std: float = 0.3,
) -> tuple[Observations, Frame]:
    """Render the scene and turn the object's pixels into stereo GP observations.

    The sensor model is :func:`torch_gpis.sensing.stereo` (triangulation covariance, large
    along the ray); its viewing-direction normals are replaced by the depth-image normals of
    :func:`object_points` and observed as gradients with noise ``normal_std`` per component.

    Args:
        scene: The scene (its object is the body segmented).
        config: Camera settings.
        generator: Random generator for the noise.
        normal_std: Standard deviation of each component of the estimated unit normal.

    Returns:
        The :class:`~torch_gpis.sensing.Observations` `(N, 3)` and the rendered frame.
    """
    cfg = config if config is not None else CameraConfig()
    frame = render(scene, cfg)
    points, normals = object_points(frame, scene.object_id, cfg, generator)
    obs = stereo(points, cfg.stereo_camera(points.dtype), with_normals=True)
    eye = torch.eye(3, dtype=points.dtype)
    obs = replace(
        obs, normals=normals, normal_noise=(normal_std**2 * eye).expand_as(obs.normal_noise)
    )
    return obs, frame
