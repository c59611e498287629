"""Tests of torch_gpis.sim.episode: short closed-loop episodes, determinism, failures."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pb = pytest.importorskip("pybullet")

from torch_gpis.control.robot import Robot  # noqa: E402
from torch_gpis.errors import InputDataError  # noqa: E402
from torch_gpis.sim.episode import EpisodeConfig, GraspEpisodes, run_episodes  # noqa: E402
from torch_gpis.sim.scene import ObjectSpec  # noqa: E402

# Short episodes: a brief hold keeps the suite fast; the lift is the full 10 cm.
SHORT = {"hold_time": 0.5, "max_reach_ticks": 80, "max_close_ticks": 20}


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


@pytest.fixture(scope="module")
def ball_episode(robot):
    cfg = EpisodeConfig(seed=3, **SHORT)
    return run_episodes([ObjectSpec("ball", position=(0.55, 0.0))], cfg, robot=robot)


def test_parametric_ball_is_grasped_lifted_and_held(ball_episode):
    o = ball_episode.outcomes[0]
    assert o.success and o.reason is None
    assert o.lift == pytest.approx(0.10, abs=0.02)  # lifted by the commanded 10 cm
    assert o.slip < 0.01  # stays in the hand
    assert min(o.finger_pressure) >= 3000.0  # every finger passed the threshold
    assert o.time_to_contact is not None and o.contact_count > 0
    tr = ball_episode.trajectory
    T = len(tr["time"])
    assert tr["q"].shape == (T, 1, 14) and tr["pressure"].shape == (T, 1, 6)
    assert tr["tip_f"].shape == (T, 1, 3) and tr["object"].shape == (T, 1, 3)
    # Phases run in order and the object ends 10 cm up.
    assert (np.diff(tr["phase"][:, 0]) >= 0).all()
    assert tr["object"][-1, 0, 2] - tr["object"][0, 0, 2] == pytest.approx(0.10, abs=0.02)


def test_ball_grasp_quality_is_recorded_and_in_force_closure(ball_episode):
    o = ball_episode.outcomes[0]
    for eps in (o.epsilon, o.epsilon_true):
        assert isinstance(eps, float) and np.isfinite(eps) and eps >= 0.0
    assert o.force_closure == (o.epsilon > 0.0)
    # Three fingers squeeze the lifted ball from around it: the sensed grasp and the exact one
    # are in force closure.
    assert o.success and o.force_closure and o.epsilon_true > 0.0


def test_episode_is_deterministic_for_a_seed(robot, ball_episode):
    # Within one process a repeat agrees to round-off, not always bit for bit: MKL and torch's
    # vectorised kernels pick code paths by the operands' memory alignment (docs/episodes.md).
    # Separate worker processes are bit-identical (tests/evaluation/test_runner.py).
    again = run_episodes(
        [ObjectSpec("ball", position=(0.55, 0.0))], EpisodeConfig(seed=3, **SHORT), robot=robot
    )
    for k, v in ball_episode.trajectory.items():
        if np.issubdtype(np.asarray(v).dtype, np.floating):
            np.testing.assert_allclose(again.trajectory[k], v, rtol=1e-6, atol=1e-7, err_msg=k)
        else:
            np.testing.assert_array_equal(again.trajectory[k], v, err_msg=k)
    a, b = again.outcomes[0], ball_episode.outcomes[0]
    assert (a.success, a.reason, a.ticks) == (b.success, b.reason, b.ticks)
    np.testing.assert_allclose(a.final_pressure, b.final_pressure, rtol=1e-6, atol=1e-3)


def test_a_failing_environment_does_not_stop_the_batch(robot):
    def fault(tick, scenes):
        if tick == 3:
            pb.disconnect(scenes[0].client)  # environment 0 loses its simulator
        if tick == 5:
            # environment 1's object is thrown off the table
            s = scenes[1]
            pb.resetBasePositionAndOrientation(
                s.object_id, [2.0, 0.0, 0.5], [0, 0, 0, 1], physicsClientId=s.client
            )

    specs = [ObjectSpec("ball", position=(0.55, 0.0))] * 3
    cfg = EpisodeConfig(**{**SHORT, "hold_time": 0.2})
    res = GraspEpisodes(specs, cfg, robot=robot, fault=fault).run()
    a, b, c = res.outcomes
    assert not a.success and "lost connection" in a.reason
    assert not b.success and b.reason == "object thrown off the table"
    assert c.success, c.reason  # the third environment finished its episode normally
    assert np.isnan(res.trajectory["object"][-1, 0]).all()


def test_an_object_that_falls_through_the_table_ends_the_episode_with_that_reason(robot):
    # a 6 mm cube falls through the table while it settles: the camera would see no pixel of
    # it, and "perception failed" would hide why
    specs = [ObjectSpec("random_urdfs/168/168.urdf", position=(0.55, 0.0))]
    res = GraspEpisodes(specs, EpisodeConfig(shape_source="camera+explore", **SHORT),
                        robot=robot).run()  # fmt: skip
    out = res.outcomes[0]
    assert not out.success
    assert out.reason.startswith("the object did not come to rest on the table"), out.reason


def test_nan_state_is_a_recorded_failure(robot):
    def fault(tick, scenes):
        if tick == 2:
            # A NaN pushed into the physics state poisons the object's pose.
            pb.resetBaseVelocity(scenes[0].object_id, [float("nan")] * 3,
                                 physicsClientId=scenes[0].client)  # fmt: skip

    cfg = EpisodeConfig(**{**SHORT, "hold_time": 0.2})
    res = GraspEpisodes([ObjectSpec("box")], cfg, robot=robot, fault=fault).run()
    assert not res.outcomes[0].success
    assert res.outcomes[0].reason == "NaN in the simulated state"


def test_bad_config_names_the_argument():
    with pytest.raises(InputDataError, match="shape_source"):
        EpisodeConfig(shape_source="lidar")
    for bad in (-0.01, float("nan")):
        with pytest.raises(InputDataError, match="start_clearance"):
            EpisodeConfig(start_clearance=bad)
    with pytest.raises(InputDataError, match="objects"):
        GraspEpisodes([])
    for bad in ({"lift_ik_tolerance": -1e-6}, {"lift_ik_tolerance": float("nan")},
                {"lift_ik_iterations": 0}):  # fmt: skip
        with pytest.raises(InputDataError, match="lift_ik"):
            EpisodeConfig(**bad)


def test_lift_ik_stops_each_world_at_its_tolerance_whatever_its_batch_mates(robot):
    ge = GraspEpisodes([ObjectSpec("box")], EpisodeConfig(**SHORT), robot=robot)
    q = robot.home(batch=3)
    q[1, :7] += 0.05
    q[2, 0] += 0.1
    start = robot.forward(q, jacobian=False).pos[:, ge._lift_index]
    # a lift tick's 4 mm, a world already there, a sideways and upward 6 mm
    shift = torch.tensor([[0.0, 0.0, 0.004], [0.0, 0.0, 0.0], [0.004, 0.0, 0.0045]]).double()
    together = ge._shift_ik(start, q, shift)
    for i in range(3):  # alone, each world stops where it does in the batch
        assert torch.equal(ge._shift_ik(start[i : i + 1], q[i : i + 1], shift[i : i + 1]),
                           together[i : i + 1])  # fmt: skip
    assert torch.equal(together[1], q[1])

    def error(qs):
        reached = robot.forward(qs, jacobian=False).pos[:, ge._lift_index]
        return (start + shift[:, None] - reached).abs().amax((1, 2))

    err = error(together)
    assert bool((err < ge.config.lift_ik_tolerance).all())
    every = GraspEpisodes(
        [ObjectSpec("box")], EpisodeConfig(lift_ik_tolerance=0.0, **SHORT), robot=robot
    )
    tight = error(every._shift_ik(start, q, shift))
    assert float(tight.max()) < 1e-7 and bool((tight[[0, 2]] < err[[0, 2]] / 10).all())


def test_camera_gp_source_runs_batched(robot):
    specs = [ObjectSpec("cylinder", position=(0.55, 0.0)), ObjectSpec("box", position=(0.5, 0.1))]
    # Fewer camera points and a shorter reach keep the GP small and the test quick.
    cfg = EpisodeConfig(
        shape_source="camera+touch", gp_max_points=60,
        **{**SHORT, "hold_time": 0.2, "max_reach_ticks": 50},
    )  # fmt: skip
    ep = GraspEpisodes(specs, cfg, robot=robot)
    res = ep.run()
    assert len(res.outcomes) == 2
    for o in res.outcomes:
        assert o.shape_source == "camera+touch"
        assert o.success or o.reason  # every failure has a reason
    assert sum(o.touch_observations for o in res.outcomes) > 0
    torch.testing.assert_close(
        torch.tensor(res.trajectory["time"][:3]), torch.tensor([0.0, 0.05, 0.1]).double()
    )


@pytest.mark.parametrize("source", ["camera+touch", "parametric"])
def test_a_gp_reach_starts_over_the_estimate_and_parametric_from_home(robot, source):
    """``start_over``: the fingertips' centroid above the estimate's centre, clear of its top."""
    cfg = EpisodeConfig(shape_source=source, gp_max_points=60, **SHORT)
    ge = GraspEpisodes([ObjectSpec("box", position=(0.5, 0.13), yaw=0.4)], cfg, robot=robot)
    ge._open()
    try:
        q = ge.q_cmd[0]
        tips = robot.forward(q[None], jacobian=False).pos[0, ge.tip_index]
        home = robot.forward(robot.home()[None], jacobian=False).pos[0, ge.tip_index]
        measured = torch.as_tensor(ge.envs[0].scene.joint_positions())
        torch.testing.assert_close(measured, q.to(measured), atol=1e-6, rtol=0)  # put there
        if source == "parametric":
            torch.testing.assert_close(q, robot.home().to(q))
            return
        centre = ge.centers[0]
        assert float((tips[:, :2].mean(0) - centre[:2]).norm()) < 0.005
        assert float((home[:, :2].mean(0) - centre[:2]).norm()) > 0.1  # it did move
        assert float(tips[:, 2].min()) >= float(ge.tops[0]) + cfg.start_clearance - 0.005
    finally:
        ge.envs[0].scene.close()
