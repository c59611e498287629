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
