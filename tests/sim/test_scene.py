"""Tests of torch_gpis.sim.scene: FK agreement with PyBullet, coupling, placement, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("pybullet")

from tests.helpers import box_obj, gen  # noqa: E402
from torch_gpis.control.robot import Robot  # noqa: E402
from torch_gpis.errors import InputDataError  # noqa: E402
from torch_gpis.sim.scene import ObjectSpec, Scene, SceneConfig, on_table  # noqa: E402


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


@pytest.fixture(scope="module")
def scene(robot):
    s = Scene(ObjectSpec("box"), robot=robot)
    yield s
    s.close()


def test_fk_matches_pybullet_link_states(robot, scene):
    lo, hi = robot.limits()
    q = lo + (hi - lo) * torch.rand(12, robot.n_joints, generator=gen(3), dtype=torch.float64)
    frames = robot.frames(q)  # (F, B, 4, 4)
    chain = robot._chain(torch.float64, torch.device("cpu"))
    links = [n for n in scene.link_ids if n in chain.frame_to_idx]
    assert len(links) == len(scene.link_ids)  # every PyBullet link is a kinematic frame
    for b in range(q.shape[0]):
        scene.reset_robot(q[b])
        for name in links:
            pos, rot = scene.link_frame(name)
            t = frames[chain.frame_to_idx[name], b]
            torch.testing.assert_close(t[:3, 3], torch.from_numpy(pos), atol=1e-6, rtol=0)
            torch.testing.assert_close(t[:3, :3], torch.from_numpy(rot), atol=1e-6, rtol=0)


def test_coupled_knuckle_is_commanded_with_the_mimic_multiplier(robot, scene):
    q = robot.home()
    scene.reset_robot(q)
    q[robot.joint_index("knuckle_joint")] = 0.8
    scene.command(q)
    scene.step(240)
    import pybullet as pb

    j2 = scene.joint_ids[robot.urdf_joint_names.index("f2_knuckle_joint")]
    angle = pb.getJointState(scene.robot_id, j2, physicsClientId=scene.client)[0]
    torch.testing.assert_close(torch.tensor(angle), torch.tensor(-0.8), atol=5e-3, rtol=0)
    # Position control tracks the whole posture (arm under gravity included) to a few mrad.
    torch.testing.assert_close(scene.joint_positions(), q, atol=5e-3, rtol=0)


@pytest.mark.parametrize("kind", ["box", "cylinder", "ball"])
def test_paper_objects_rest_on_a_raised_table(robot, kind):
    s = Scene(ObjectSpec(kind, position=(0.5, 0.1)), SceneConfig(table_height=0.1), robot=robot)
    try:
        pos, _ = s.object_pose()
        half = {"box": 0.05, "cylinder": 0.06, "ball": 0.04}[kind]
        torch.testing.assert_close(
            torch.from_numpy(pos), torch.tensor([0.5, 0.1, 0.1 + half], dtype=torch.float64),
            atol=1e-3, rtol=0,
        )  # fmt: skip
        import pybullet as pb

        mass = pb.getDynamicsInfo(s.object_id, -1, physicsClientId=s.client)[0]
        assert mass == pytest.approx({"box": 0.2, "cylinder": 0.3, "ball": 0.1}[kind])
    finally:
        s.close()


def test_pybullet_data_urdf_object_is_dropped_onto_the_table(robot):
    s = Scene(ObjectSpec("duck_vhacd.urdf", position=(0.55, 0.0)), robot=robot)
    try:
        import pybullet as pb

        s.step(240)
        # At rest on the table: touching it, not moving, not sunk (the AABB includes Bullet's
        # collision margin, hence the centimetre).
        assert pb.getContactPoints(s.object_id, s.table_id, physicsClientId=s.client)
        v, _ = pb.getBaseVelocity(s.object_id, physicsClientId=s.client)
        assert np.linalg.norm(v) < 1e-2
        lo, _ = pb.getAABB(s.object_id, -1, physicsClientId=s.client)
        assert -0.02 < lo[2] < 0.005
        torch.testing.assert_close(torch.from_numpy(s.object_pose()[0][:2]),
                                   torch.tensor([0.55, 0.0], dtype=torch.float64),
                                   atol=0.02, rtol=0)  # fmt: skip
        assert s.settled_on_table
    finally:
        s.close()


def test_on_table_needs_the_base_over_the_table_and_not_below_its_top():
    assert on_table([0.55, 0.0, 0.03], 0.0)
    assert on_table([0.55, 0.0, -0.015], 0.0)  # sunk a little into it: still resting on it
    assert not on_table([0.55, 0.0, -0.5], 0.0)  # fell through
    assert not on_table([1.5, 0.0, 0.03], 0.0)  # beside the table
    assert not on_table([0.55, 0.7, 0.03], 0.0)
    assert on_table([0.55, 0.0, 0.73], 0.72)  # a raised table


@pytest.mark.parametrize(
    "kind, where",
    [
        ("random_urdfs/168/168.urdf", "through"),  # a 6 mm cube: thinner than Bullet's margin
        ("soccerball.urdf", "off"),  # a 1 m ball rolls off the table
    ],
)
def test_an_object_that_does_not_rest_on_the_table_is_flagged(robot, kind, where):
    s = Scene(ObjectSpec(kind, position=(0.55, 0.0)), robot=robot)
    try:
        assert not s.settled_on_table
        pos = s.object_start[0]
        if where == "through":
            assert pos[2] < -0.1 and abs(pos[0] - 0.55) < 0.05
        else:
            assert not (0.22 <= pos[0] <= 1.02 and -0.5 <= pos[1] <= 0.5) or pos[2] < -0.1
    finally:
        s.close()


def test_a_mesh_far_from_its_files_origin_rests_where_it_was_placed(robot, tmp_path):
    # a 4 x 6 x 8 cm box whose vertices lie 30 cm from the file's origin (as pybullet_data's
    # toys/*.obj do): the body's frame, its centre of mass, must be the box's centre
    obj = box_obj(tmp_path / "offset_box.obj")
    import pybullet as pb

    s = Scene(ObjectSpec(str(obj), position=(0.55, 0.05)), robot=robot)
    try:
        assert s.settled_on_table
        pos = s.object_start[0]
        np.testing.assert_allclose(pos, [0.55, 0.05, 0.04], atol=0.005)
        lo, hi = pb.getAABB(s.object_id, -1, physicsClientId=s.client)
        np.testing.assert_allclose((np.array(lo) + hi) / 2, pos, atol=0.003)
        s.step(240)  # a second later it has not moved: its mass is inside its footprint
        np.testing.assert_allclose(s.object_pose()[0], pos, atol=1e-3)
    finally:
        s.close()


def test_an_object_file_pybullet_cannot_load_names_the_file(robot, tmp_path):
    import pybullet as pb

    urdf = tmp_path / "broken.urdf"
    urdf.write_text(
        '<?xml version="1.0"?><robot name="broken"><link name="base_link">'
        '<inertial><mass value="0.1"/><inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" '
        'iyz="0" izz="1e-4"/></inertial><collision><geometry>'
        '<mesh filename="no_such_mesh.obj"/></geometry></collision></link></robot>'
    )
    with pytest.raises(pb.error, match="broken.urdf"):
        Scene(ObjectSpec(str(urdf), position=(0.55, 0.0)), robot=robot)


def test_bad_object_specs_name_the_argument():
    with pytest.raises(InputDataError, match="kind"):
        ObjectSpec("no_such_object.urdf")
    with pytest.raises(InputDataError, match="size"):
        ObjectSpec("box", size=(0.1, 0.1))
    with pytest.raises(InputDataError, match="position"):
        ObjectSpec("ball", position=(0.5, float("nan")))


def test_pads_get_torsional_friction_and_the_other_links_none(robot):
    import pybullet as pb

    s = Scene(ObjectSpec("box"), SceneConfig(pad_spinning_friction=0.004), robot=robot)
    try:
        links = range(-1, pb.getNumJoints(s.robot_id, physicsClientId=s.client))
        info = {j: pb.getDynamicsInfo(s.robot_id, j, physicsClientId=s.client) for j in links}
        assert len(s.pad_links) == 6
        for j, d in info.items():
            lateral, spinning = d[1], d[7]
            if j in s.pad_links:
                assert (lateral, spinning) == pytest.approx((1.0, 0.004))
            else:
                assert (lateral, spinning) == pytest.approx((0.5, 0.0))
    finally:
        s.close()


def _rollout(robot, obj: ObjectSpec) -> tuple[np.ndarray, Scene]:
    """Object pose and joints after a commanded move of 300 steps (the scene closed)."""
    s = Scene(obj, robot=robot)
    q = robot.home().clone()
    q[1] += 0.3
    q[robot.joint_index("knuckle_joint")] = 0.5
    s.command(q)
    s.step(300)
    out = np.concatenate([*s.object_pose(), s.joint_positions().numpy()])
    s.close()
    return out, s


def test_a_reused_client_gives_the_physics_of_a_fresh_one(robot, monkeypatch):
    """A closed scene's DIRECT client serves the next scene; its world is reset bit for bit."""
    import pybullet as pb

    from torch_gpis.sim import scene as scene_mod

    objs = [ObjectSpec("box", (0.55, 0.02), 0.3), ObjectSpec("ball", (0.5, -0.05))]
    monkeypatch.setattr(scene_mod, "_FREE_CLIENTS", [])
    monkeypatch.setattr(scene_mod, "MAX_FREE_CLIENTS", 0)  # every scene on a new client
    fresh = [_rollout(robot, o)[0] for o in objs]
    assert scene_mod._FREE_CLIENTS == []
    monkeypatch.setattr(scene_mod, "MAX_FREE_CLIENTS", 64)
    first, s = _rollout(robot, objs[1])  # leaves a ball's world on the free client
    (c,) = scene_mod._FREE_CLIENTS
    reused = [_rollout(robot, o)[0] for o in objs]
    assert scene_mod._FREE_CLIENTS == [c]  # the same client served both
    for a, b in zip(fresh, reused, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(first, fresh[1])
    s.close()  # twice: nothing happens, the free client stays once
    assert scene_mod._FREE_CLIENTS == [c] and s.client == -1
    with pytest.raises(pb.error):
        s.object_pose()  # a closed scene no longer reaches any world
    pb.disconnect(c)
    s2 = Scene(objs[0], robot=robot)  # the disconnected free client is skipped: a new one
    assert scene_mod._FREE_CLIENTS == [] and pb.isConnected(s2.client)
    s2.close()
