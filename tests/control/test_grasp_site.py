"""Grasp sites from an estimate (torch_gpis.control.grasp_site) and the reach onto them."""

from __future__ import annotations

import math

import pytest
import torch

from torch_gpis.control import ControllerConfig, ReachGraspController
from torch_gpis.control.grasp_site import grasp_sites, ray_to_surface
from torch_gpis.control.robot import TIPS, Robot
from torch_gpis.control.rollout import rollout
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.shapes import Box, Sphere
from torch_gpis.shapes.combinators import inflate

F64 = torch.float64


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


def flat_boxes(height: float = 0.025):
    """Three flat boxes (10-12 x 6-10 x ``height``), yawed, on the table (z = 0)."""
    c = torch.tensor([[0.55, 0.0, 0.0], [0.5, 0.1, 0.0], [0.6, -0.08, 0.0]], dtype=F64)
    c[:, 2] = height / 2
    half = torch.tensor([[0.06, 0.035, 0.0], [0.04, 0.05, 0.0], [0.05, 0.03, 0.0]], dtype=F64)
    half[:, 2] = height / 2
    yaw = torch.tensor([0.4, 0.0, -0.7], dtype=F64)
    return Box(c, half, yaw=yaw), c, half, yaw


def home_tips(robot: Robot, n: int) -> torch.Tensor:
    return robot.forward(robot.home(n), jacobian=False).pos[:, robot.index(*TIPS)]


def test_ray_to_surface_on_a_sphere():
    ball = Sphere(torch.tensor([[0.1, 0.2, 0.3]], dtype=F64), 0.05)
    start = torch.tensor([[[0.1, 0.2, 0.3], [0.12, 0.2, 0.3], [0.3, 0.2, 0.3]]], dtype=F64)
    d = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]], dtype=F64)
    dist, found = ray_to_surface(ball, start, d, torch.tensor([0.2], dtype=F64))
    assert found.tolist() == [[True, True, False]]  # the last starts outside
    torch.testing.assert_close(dist[0, :2], torch.tensor([0.05, math.sqrt(0.05**2 - 0.02**2)],
                                                         dtype=F64), atol=1e-7, rtol=0)  # fmt: skip


@pytest.mark.parametrize("standoff", [0.0, 0.025])
def test_sites_beside_a_flat_box_across_its_width(robot, standoff):
    box, c, half, yaw = flat_boxes(0.025)
    drv = inflate(box, standoff) if standoff else box
    n = c.shape[0]
    tips = home_tips(robot, n)
    out = grasp_sites(drv, c, half.norm(dim=-1), tips, 0.0, torch.full((n,), standoff, dtype=F64))
    assert out.valid.all()
    torch.testing.assert_close(out.top, torch.full((n,), 0.025, dtype=F64), atol=1e-6, rtol=0)
    # Mid-height 1.25 cm is below the 2.5 cm clearance, and that is above the top less 5 mm.
    torch.testing.assert_close(out.sites[..., 2], torch.full((n, 3), 0.02, dtype=F64))
    # Box frame: the minor axis is local y for the first and last box, local x for the second.
    rot = torch.stack([yaw.cos(), yaw.sin(), -yaw.sin(), yaw.cos()], -1).reshape(n, 2, 2)
    local = (out.sites[..., :2] - c[:, None, :2]) @ rot.mT  # (n, 3, 2): (x, y) in the box
    minor = torch.tensor([1, 0, 1])
    for b in range(n):
        m, w = int(minor[b]), float(half[b, int(minor[b])]) + standoff
        across = local[b, :, m]
        # The thumb on one side, both fingers on the other, on the faces (1 mm grid bias).
        torch.testing.assert_close(across.abs(), torch.full((3,), w, dtype=F64), atol=2e-3,
                                   rtol=0)  # fmt: skip
        assert float(across[2] * across[0]) < 0 and float(across[2] * across[1]) < 0
        along = local[b, :, 1 - m]
        # The fingers 5 cm apart along the major axis (the lattice's axes are within a degree).
        assert abs(abs(float(along[0] - along[1])) - 0.05) < 1e-4
        assert abs(float(out.axis[b, :2] @ rot[b, m])) > math.cos(math.radians(1.0))
        assert abs(float(along[2])) < 4e-3  # the thumb opposite the fingers' middle
    # Outward directions are horizontal, unit, and point away from the box.
    assert float(out.outward[..., 2].abs().max()) == 0.0
    torch.testing.assert_close(out.outward.norm(dim=-1), torch.ones(n, 3, dtype=F64))
    assert bool((((out.sites - out.center[:, None]) * out.outward).sum(-1) > 0.02).all())


def test_site_height_is_mid_height_on_a_tall_box(robot):
    c = torch.tensor([[0.55, 0.05, 0.06]], dtype=F64)
    box = Box(c, torch.tensor([[0.03, 0.05, 0.06]], dtype=F64))
    out = grasp_sites(inflate(box, 0.02), c, torch.tensor([0.09], dtype=F64),
                      home_tips(robot, 1), 0.0, torch.tensor([0.02], dtype=F64))  # fmt: skip
    assert bool(out.valid[0])
    torch.testing.assert_close(out.sites[0, :, 2], torch.full((3,), 0.06, dtype=F64), atol=1e-5,
                               rtol=0)  # fmt: skip
    torch.testing.assert_close(out.sites[0, :, 0].abs().sub(0.55).abs(),
                               torch.full((3,), 0.05, dtype=F64), atol=2e-3, rtol=0)  # fmt: skip
    # The thumb goes where it faces at home: the side of the fingers' mean it is on.
    tips = home_tips(robot, 1)[0]
    side = float(((tips[2] - tips[:2].mean(0)) * out.axis[0]).sum())
    assert side > 0


def test_a_depth_puts_a_tall_box_sites_near_its_top(robot):
    c = torch.tensor([[0.55, 0.05, 0.06]], dtype=F64)  # 12 cm tall: mid-height 6 cm
    box = Box(c, torch.tensor([[0.03, 0.05, 0.06]], dtype=F64))
    args = (inflate(box, 0.02), c, torch.tensor([0.09], dtype=F64), home_tips(robot, 1), 0.0,
            torch.tensor([0.02], dtype=F64))  # fmt: skip
    out = grasp_sites(*args, depth=0.025)
    assert bool(out.valid[0])
    torch.testing.assert_close(out.sites[0, :, 2], torch.full((3,), 0.095, dtype=F64), atol=1e-5,
                               rtol=0)  # fmt: skip
    # A depth beyond mid-height changes nothing.
    deep = grasp_sites(*args, depth=0.08)
    torch.testing.assert_close(deep.sites[0, :, 2], torch.full((3,), 0.06, dtype=F64), atol=1e-5,
                               rtol=0)  # fmt: skip
    with pytest.raises(InputDataError, match="depth"):
        grasp_sites(*args, depth=0.0)


def test_no_sites_where_the_estimate_is_empty(robot):
    ball = Sphere(torch.tensor([[0.5, 0.0, 0.3]], dtype=F64), 0.03)  # far from the search cube
    out = grasp_sites(ball, torch.tensor([[0.5, 0.0, 0.05]], dtype=F64),
                      torch.tensor([0.05], dtype=F64), home_tips(robot, 1), 0.0,
                      torch.tensor([0.0], dtype=F64))  # fmt: skip
    assert not bool(out.valid[0])


def test_bad_inputs(robot):
    box, c, half, _ = flat_boxes()
    tips, s = home_tips(robot, 3), torch.zeros(3, dtype=F64)
    with pytest.raises(ShapeError, match="tips"):
        grasp_sites(box, c, half.norm(dim=-1), tips[:, :2], 0.0, s)
    with pytest.raises(ShapeError, match="center"):
        grasp_sites(box, c[:, :2], half.norm(dim=-1), tips, 0.0, s)
    with pytest.raises(InputDataError, match="grid"):
        grasp_sites(box, c, half.norm(dim=-1), tips, 0.0, s, grid=2)
    ctl = ReachGraspController(robot)
    q = robot.home(3)
    with pytest.raises(InputDataError, match="together"):
        ctl.step(box, q, sites=tips)
    with pytest.raises(ShapeError, match="site_scale"):
        ctl.step(box, q, sites=tips, site_scale=s[:2])


def test_reach_onto_sites_beside_a_flat_box(robot):
    # A flat box and the GP source's standoff: the plain reach ends with the tips above the
    # top face; with the sites the tips rest within 3 mm of them, below the top, on the surface.
    box, c, half, _ = flat_boxes(0.025)
    standoff = 0.025
    drv = inflate(box, standoff)
    n = c.shape[0]
    q0 = robot.home(n)
    out = grasp_sites(drv, c, half.norm(dim=-1), home_tips(robot, n), 0.0,
                      torch.full((n,), standoff, dtype=F64))  # fmt: skip
    ctl = ReachGraspController(robot, ControllerConfig())
    tips = {}
    for scale in (0.0, 1.0):
        traj = rollout(ctl, drv, q0, steps=300, approach=c, sites=out.sites,
                       site_scale=torch.full((n,), scale, dtype=F64))  # fmt: skip
        assert bool(traj.converged.all()) or scale == 0.0  # (one plain reach keeps sliding)
        tips[scale] = robot.forward(traj.final, jacobian=False).pos[:, robot.index(*TIPS)]
    assert bool((tips[0.0][..., 2].amax(-1) > 0.025).all())  # plain: some tip above the top
    assert float((tips[1.0] - out.sites).norm(dim=-1).max()) < 3e-3
    assert float(tips[1.0][..., 2].max()) < 0.025 - 2e-3  # all beside, below the top face
    d = box.signed_distance(tips[1.0])
    torch.testing.assert_close(d, torch.full_like(d, standoff), atol=1.5e-3, rtol=0)


def test_a_given_top_sets_the_height(robot):
    # A camera's top (its highest seen points) overrides the ray's: mid-height of 6 cm is 3 cm.
    box, c, half, _ = flat_boxes(0.025)
    drv, n = inflate(box, 0.025), c.shape[0]
    s = torch.full((n,), 0.025, dtype=F64)
    top = torch.full((n,), 0.06, dtype=F64)
    out = grasp_sites(drv, c, half.norm(dim=-1), home_tips(robot, n), 0.0, s, top=top)
    assert out.valid.all() and torch.equal(out.top, top)
    torch.testing.assert_close(out.sites[..., 2], torch.full((n, 3), 0.03, dtype=F64))
    with pytest.raises(ShapeError, match="top"):
        grasp_sites(drv, c, half.norm(dim=-1), home_tips(robot, n), 0.0, s, top=top[:1])
