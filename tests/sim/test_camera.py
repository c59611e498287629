"""Tests of torch_gpis.sim.camera: back-projection onto the known surface, stereo noise level."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("pybullet")

from tests.helpers import gen  # noqa: E402
from torch_gpis.control.robot import Robot  # noqa: E402
from torch_gpis.errors import InputDataError  # noqa: E402
from torch_gpis.shapes import Box  # noqa: E402
from torch_gpis.sim.camera import CameraConfig, object_points, observe, render  # noqa: E402
from torch_gpis.sim.scene import ObjectSpec, Scene  # noqa: E402

YAW = 0.4


@pytest.fixture(scope="module")
def scene():
    robot = Robot()
    s = Scene(ObjectSpec("box", position=(0.52, -0.08), yaw=YAW), robot=robot)
    q = robot.home()
    q[:7] = 0.0  # arm upright, out of the view
    s.reset_robot(q)
    yield s
    s.close()


def true_box(scene) -> Box:
    c = torch.from_numpy(scene.object_pose()[0])
    half = torch.tensor([0.03, 0.025, 0.05], dtype=torch.float64)
    return Box(c, half, yaw=torch.tensor(YAW, dtype=torch.float64))


def test_noise_free_points_lie_on_the_box(scene):
    frame = render(scene)
    assert frame.depth.shape == (240, 320) and (frame.segmentation == scene.object_id).sum() > 300
    p, n = object_points(frame, scene.object_id, noise=False)
    d = true_box(scene).signed_distance(p)
    # Within the renderer's depth quantisation and a pixel's footprint (~2 mm at 0.9 m).
    assert float(d.abs().max()) < 2e-3
    # Depth-image normals agree with the true face normals away from the edges.
    _, g = true_box(scene).mean_and_grad(p)
    cos = (g / g.norm(dim=-1, keepdim=True) * n).sum(-1)
    assert float(cos.median()) > 0.99


def test_stereo_noise_matches_the_sensor_model(scene):
    cfg = CameraConfig(max_points=0)
    p, _ = object_points(render(scene, cfg), scene.object_id, cfg, generator=gen(1))
    box = true_box(scene)
    d = box.signed_distance(p)
    _, g = box.mean_and_grad(p)
    nrm = g / g.norm(dim=-1, keepdim=True)
    cov = cfg.stereo_camera().point_covariance(p)
    std = torch.einsum("ni,nij,nj->n", nrm, cov, nrm).sqrt()
    z = d / std
    # Standardised distances: mean near 0, spread near 1 (the model's own covariance).
    assert abs(float(z.mean())) < 0.25
    assert 0.75 < float(z.std()) < 1.35


def test_observe_builds_stereo_observations(scene):
    obs, frame = observe(scene, generator=gen(0))
    assert obs.points.shape == (150, 3) and bool(obs.normal_mask.all())
    # Triangulation covariance: depth variance (along the ray) exceeds the lateral one.
    ev = torch.linalg.eigvalsh(obs.point_cov)
    assert bool((ev[:, -1] > 4 * ev[:, 0]).all())
    torch.testing.assert_close(obs.normals.norm(dim=-1), torch.ones(150, dtype=torch.float64))


def test_unseen_body_is_an_error(scene):
    with pytest.raises(InputDataError, match="pixel"):
        object_points(render(scene), body=999)


def _whole_image_points(frame, body, cfg, generator):
    """The plain reference: triangulate every pixel, then keep the object's (as object_points)."""
    cam, (h, w), k = cfg.stereo_camera(), frame.depth.shape, 2
    ii, jj = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    uv = torch.stack([jj + 0.5 - w / 2, ii + 0.5 - h / 2], -1).to(torch.float64)
    disparity = cfg.focal_length * cfg.baseline / torch.tensor(frame.depth)
    uv = uv + cfg.pixel_std * torch.randn(uv.shape, generator=generator, dtype=torch.float64)
    disparity = disparity + cfg.disparity_std * torch.randn(
        disparity.shape, generator=generator, dtype=torch.float64
    )
    pts = cam.triangulate(uv.reshape(1, -1, 2), disparity.clamp_min(1e-3).reshape(1, -1))
    pts = pts[0].reshape(h, w, 3)
    du, dv = torch.zeros_like(pts), torch.zeros_like(pts)
    du[:, k:-k] = pts[:, 2 * k :] - pts[:, : -2 * k]
    dv[k:-k] = pts[2 * k :] - pts[: -2 * k]
    nrm = torch.linalg.cross(dv, du)
    nrm = torch.where((nrm * (torch.tensor(cfg.eye) - pts)).sum(-1, keepdim=True) < 0, -nrm, nrm)
    m = torch.tensor(frame.segmentation == body)
    inner = m.clone()
    inner[:k] = inner[-k:] = inner[:, :k] = inner[:, -k:] = False
    inner[k:-k] &= m[2 * k :] & m[: -2 * k]
    inner[:, k:-k] &= m[:, 2 * k :] & m[:, : -2 * k]
    good = inner & (nrm.norm(dim=-1) > 1e-9)
    p, n = pts[good], nrm[good]
    idx = torch.randperm(p.shape[0], generator=generator)[: cfg.max_points].sort().values
    return p[idx], (n / n.norm(dim=-1, keepdim=True))[idx]


@pytest.mark.parametrize("zoom", [1.0, 6.0])  # 6: the box fills the view, cut by its borders
def test_points_of_the_object_crop_equal_the_whole_images(scene, zoom):
    cfg = CameraConfig(focal_length=400.0 * zoom, target=(0.52, -0.08, 0.05))
    frame = render(scene, cfg)
    seg = frame.segmentation == scene.object_id
    touches_border = bool(seg[0].any() or seg[-1].any() or seg[:, 0].any() or seg[:, -1].any())
    assert touches_border == (zoom > 1)
    p, n = object_points(frame, scene.object_id, cfg, generator=gen(3))
    p_ref, n_ref = _whole_image_points(frame, scene.object_id, cfg, gen(3))
    torch.testing.assert_close(p, p_ref, rtol=0, atol=0)
    torch.testing.assert_close(n, n_ref, rtol=0, atol=0)
