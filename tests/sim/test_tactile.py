"""Tests of torch_gpis.sim.tactile: pressure = weight / area on a horizontal pad, cells, normals."""

from __future__ import annotations

import math

import pytest
import torch

pb = pytest.importorskip("pybullet")

from torch_gpis.control.robot import PADS, Robot  # noqa: E402
from torch_gpis.geometry.grasp_quality import epsilon_quality  # noqa: E402
from torch_gpis.sensing import tactile  # noqa: E402
from torch_gpis.sim.scene import ObjectSpec, Scene  # noqa: E402
from torch_gpis.sim.tactile import (  # noqa: E402
    PAD_POINT_STD,
    TactileReading,
    grasp_contacts,
    pad_geometry,
    read_tactile,
    tactile_observations,
)

MASS = 0.05  # kg


def _pad_up() -> tuple[Robot, Scene]:
    """Arm upright, the thumb's distal phalanx bent to horizontal, its pad facing up."""
    robot = Robot()
    s = Scene(ObjectSpec("box", position=(0.9, 0.4)), robot=robot)
    q = torch.zeros(robot.n_joints, dtype=torch.float64)
    # Turning the distal joint by -pi/2 points the pad normal (the finger's +x) straight up.
    q[robot.joint_index("f3_distal_joint")] = -math.pi / 2
    q[robot.joint_index("f1_proximal_joint")] = 1.2  # other fingers out of the way
    q[robot.joint_index("f2_proximal_joint")] = 1.2
    s.reset_robot(q)
    s.command(q)
    return robot, s


@pytest.fixture(scope="module")
def loaded_pad():
    """The thumb's distal pad facing up (``_pad_up``), a 2 cm cube resting on it."""
    robot, s = _pad_up()
    pos, rot = s.link_frame("f3_distal_pad")
    col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[0.01] * 3, physicsClientId=s.client)
    cube = pb.createMultiBody(baseMass=MASS, baseCollisionShapeIndex=col,
                              basePosition=[pos[0], pos[1], pos[2] + 0.0101],
                              physicsClientId=s.client)  # fmt: skip
    s.object_id = cube  # the pads now read contacts with the cube
    s.step(480)
    yield robot, s, rot
    s.close()


def test_pad_is_horizontal_and_sizes_come_from_the_urdf(loaded_pad):
    robot, s, rot = loaded_pad
    torch.testing.assert_close(torch.from_numpy(rot[:, 2]), torch.tensor([0.0, 0.0, 1.0],
                               dtype=torch.float64), atol=1e-5, rtol=0)  # fmt: skip
    sizes = pad_geometry(s)
    assert sizes[PADS.index("f3_distal_pad")] == pytest.approx((0.05, 0.03))
    assert sizes[PADS.index("f3_proximal_pad")] == pytest.approx((0.06, 0.03))


def test_pressure_of_a_resting_weight_is_weight_over_area(loaded_pad):
    _, s, _ = loaded_pad
    r = read_tactile(s)
    k = PADS.index("f3_distal_pad")
    weight = MASS * s.config.gravity
    expected = torch.zeros(1, 6, dtype=torch.float64)
    expected[0, k] = weight / (0.05 * 0.03)  # 327 Pa
    torch.testing.assert_close(r.pressure, expected, rtol=1e-3, atol=1e-6)
    torch.testing.assert_close(r.force[0, k], torch.tensor(weight, dtype=torch.float64),
                               rtol=1e-3, atol=0)  # fmt: skip
    # The cell map distributes the same force: sum(cell pressure * cell area) = force.
    cell_area = 0.05 * 0.03 / (r.cells.shape[-2] * r.cells.shape[-1])
    torch.testing.assert_close(r.cells[0, k].sum() * cell_area, r.force[0, k], rtol=1e-9, atol=0)
    assert r.finger_pressure()[0, 2] == r.pressure[0, k]


def test_contacts_given_by_the_caller_read_the_same(loaded_pad):
    """``hand``: contacts the caller queried already give the reading the scene's own do."""
    _, s, _ = loaded_pad
    hand = pb.getContactPoints(s.robot_id, s.object_id, physicsClientId=s.client)
    assert hand  # the cube rests on the pad
    own, given = read_tactile(s), read_tactile(s, hand=hand)
    for k, v in own.__dict__.items():
        assert torch.equal(v, getattr(given, k)), k
    empty = read_tactile(s, hand=())  # no contacts given: nothing felt
    assert not bool(empty.mask.any()) and float(empty.force.sum()) == 0.0


def test_contacts_become_tactile_observations(loaded_pad):
    _, s, _ = loaded_pad
    r = read_tactile(s)
    k = PADS.index("f3_distal_pad")
    assert r.mask[0].tolist() == [i == k for i in range(6)]
    # Pad model: the object's outward normal is the negated pad normal (the pad faces up, the
    # cube's bottom face points down), the location lies on the pad's outer face (its link
    # frame's height: the URDF's pad box lies below its frame) under the cube.
    # (1e-4: the loaded phalanx's motor gives a little, 1.2e-5 rad at 50 solver iterations)
    torch.testing.assert_close(r.normals[0, k], torch.tensor([0.0, 0.0, -1.0],
                               dtype=torch.float64), atol=1e-4, rtol=0)  # fmt: skip
    pos, _ = s.link_frame("f3_distal_pad")
    torch.testing.assert_close(r.points[0, k, 2], torch.tensor(pos[2], dtype=torch.float64),
                               atol=1e-7, rtol=0)  # fmt: skip
    # the simulator's contact is on the pad's face too, within the cube's resting penetration
    assert abs(float(r.contact_points[0, k, 2]) - pos[2]) < 2e-4
    # The cube (2 cm) covers the pad's middle: the cell centroid is within a cell of the
    # simulator's exact contact point, which is kept only as a diagnostic.
    err = (r.points[0, k] - r.contact_points[0, k]).norm()
    assert float(err) < 0.012
    torch.testing.assert_close(r.contact_normals[0, k], r.normals[0, k], atol=1e-4, rtol=0)
    obs = tactile(r.points, r.normals, mask=r.mask)
    assert obs.mask.tolist() == r.mask.tolist() and obs.normal_mask.tolist() == r.mask.tolist()
    pad = tactile_observations(r)
    assert pad.mask.tolist() == r.mask.tolist()
    torch.testing.assert_close(
        pad.point_cov[0, k], PAD_POINT_STD**2 * torch.eye(3, dtype=torch.float64)
    )


def test_a_contact_past_the_pad_end_is_placed_in_its_end_cell():
    """A cube resting on the phalanx's inner face past the pad's tip end (where the reach's
    fingertip contacts are): the location is the end cell's centre on the phalanx's face,
    within a few mm of the simulator's contact; the pad's last row was 11 mm away."""
    _, s = _pad_up()
    try:
        pos, rot = s.link_frame("f3_distal_pad")
        # the pad spans x in [-25, 25] mm of its frame; the phalanx's face (2 mm lower) goes on
        # to -36 mm at the fingertip: an 8 mm cube centred at -31 mm touches only that face
        centre = pos + rot @ [-0.031, 0.0, -0.002 + 0.0041]
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[0.004] * 3,
                                      physicsClientId=s.client)  # fmt: skip
        s.object_id = pb.createMultiBody(baseMass=0.01, baseCollisionShapeIndex=col,
                                         basePosition=centre.tolist(),
                                         physicsClientId=s.client)  # fmt: skip
        s.step(240)
        r = read_tactile(s)
        k = PADS.index("f3_distal_pad")
        assert bool(r.mask[0, k])
        local = (r.points[0, k].numpy() - pos) @ rot
        assert local[0] == pytest.approx(-0.0305, abs=1e-4)  # halfway from -25 to -36 mm
        assert local[2] == pytest.approx(-0.002, abs=1e-5)  # on the phalanx's face
        exact = (r.contact_points[0, k].numpy() - pos) @ rot
        assert exact[0] < -0.025  # the simulator's contact is past the pad indeed
        assert float((r.points[0, k] - r.contact_points[0, k]).norm()) < 0.005
    finally:
        s.close()


def test_stack_batches_readings(loaded_pad):
    _, s, _ = loaded_pad
    r = read_tactile(s)
    both = TactileReading.stack([r, r])
    assert both.pressure.shape == (2, 6) and both.cells.shape[:2] == (2, 6)
    torch.testing.assert_close(both.pressure[1], r.pressure[0])


def test_reading_fields_have_their_shapes_and_are_fresh_per_read(loaded_pad):
    _, s, _ = loaded_pad
    r, again = read_tactile(s), read_tactile(s, cells=(4, 2))
    shapes = {"pressure": (1, 6), "force": (1, 6), "cells": (1, 6, 5, 3), "points": (1, 6, 3),
              "normals": (1, 6, 3), "mask": (1, 6), "contacts": (1,), "hand_force": (1,),
              "contact_points": (1, 6, 3), "contact_normals": (1, 6, 3)}  # fmt: skip
    for k, shape in shapes.items():
        v = getattr(r, k)
        assert tuple(v.shape) == shape, k
        want = {"mask": torch.bool, "contacts": torch.int64}.get(k, torch.float64)
        assert v.dtype == want, k
    assert again.cells.shape == (1, 6, 4, 2)
    assert r.mask.any() and r.contacts.item() > 0 and r.hand_force.item() > 0
    before = again.pressure.clone()
    r.pressure.zero_()  # a reading owns its memory: changing one leaves the next alone
    torch.testing.assert_close(again.pressure, before)
    torch.testing.assert_close(read_tactile(s).pressure, before)


def _ring_reading(radius: float = 0.03) -> TactileReading:
    """Hand-made reading: pads 0, 2, 4 touch a ball's equator 120 degrees apart, 1, 3, 5 not."""
    ang = torch.tensor([0.0, 2 * math.pi / 3, 4 * math.pi / 3], dtype=torch.float64)
    radial = torch.stack([ang.cos(), ang.sin(), torch.zeros(3, dtype=torch.float64)], -1)
    center = torch.tensor([0.5, 0.0, 0.1], dtype=torch.float64)
    points = torch.zeros(1, 6, 3, dtype=torch.float64)
    normals = torch.zeros_like(points)
    points[0, ::2] = center + radius * radial
    normals[0, ::2] = radial  # the pad model's outward object normal
    mask = torch.tensor([[True, False, True, False, True, False]])
    z = torch.zeros(1, 6, dtype=torch.float64)
    exact_n = normals.clone()
    exact_n[0, 0] = torch.tensor([0.6, 0.0, 0.8], dtype=torch.float64)  # a tilted exact normal
    return TactileReading(
        pressure=z, force=z, cells=torch.zeros(1, 6, 5, 3, dtype=torch.float64), points=points,
        normals=normals, mask=mask, contacts=torch.tensor([3]),
        hand_force=torch.zeros(1, dtype=torch.float64), contact_points=points + 0.001,
        contact_normals=exact_n,
    )  # fmt: skip


def test_grasp_contacts_give_inward_normals_and_the_pad_mask():
    r = _ring_reading()
    pts, inward, mask = grasp_contacts(r)
    assert mask.tolist() == r.mask.tolist()
    torch.testing.assert_close(pts, r.points)
    torch.testing.assert_close(inward[0, ::2], -r.normals[0, ::2])  # the pads push inwards
    assert (inward[0, 1::2] == 0).all()  # no contact: zero, masked
    pts_x, inward_x, _ = grasp_contacts(r, exact=True)
    torch.testing.assert_close(pts_x, r.contact_points)
    torch.testing.assert_close(inward_x[0, 0], -r.contact_normals[0, 0])
    # Three pads pushing in around the equator with friction hold the ball (force closure);
    # one of them alone, or all three without friction, cannot.
    eps = epsilon_quality(pts, inward, 0.8, mask=mask)
    assert float(eps[0]) > 0.01
    one = torch.zeros_like(mask)
    one[0, 0] = True
    assert float(epsilon_quality(pts, inward, 0.8, mask=one)[0]) == 0.0
    assert float(epsilon_quality(pts, inward, 0.0, mask=mask)[0]) == 0.0
    # Padding pads change nothing: the three contacts alone give the same epsilon.
    torch.testing.assert_close(eps, epsilon_quality(pts[:, ::2], inward[:, ::2], 0.8))
