"""Exploration before the reach (shape source ``camera+explore``, docs/episodes.md)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

pytest.importorskip("pybullet")

from tests.helpers import plain_camera_estimate  # noqa: E402
from torch_gpis.control.robot import Robot  # noqa: E402
from torch_gpis.errors import InputDataError  # noqa: E402
from torch_gpis.sim.episode import PHASES, EpisodeConfig, GraspEpisodes  # noqa: E402
from torch_gpis.sim.scene import ObjectSpec  # noqa: E402

# The exploration runs in full; the grasp after it is cut short (this test is about touches).
SHORT = {"hold_time": 0.1, "max_reach_ticks": 5, "max_close_ticks": 5, "lift_time": 0.1,
         "lift_height": 0.01, "gp_max_points": 80, "attempts": 1}  # fmt: skip
EXPLORE = PHASES.index("explore")


@pytest.fixture(scope="module")
def explored():
    cfg = EpisodeConfig(shape_source="camera+explore", touches=1, **SHORT)
    spec = ObjectSpec("box", position=(0.55, 0.03), yaw=0.4)
    return GraspEpisodes([spec], cfg, robot=Robot()).run()


def test_touches_lower_the_variance_where_they_touched(explored):
    o = explored.outcomes[0]
    rec = o.explore
    json.dumps(rec)  # JSON-ready
    assert len(rec["targets"]) == 1 and len(rec["scores_after"]) == 1
    assert rec["contacts"] == [True]  # the guarded move ended at a pad contact
    assert rec["touches"] >= 1 and o.touch_observations >= rec["touches"]
    before, after = np.array(rec["scores"]), np.array(rec["scores_after"])
    # scores are the posterior distance variance (m^2): the one view leaves a few mm of
    # standard deviation there, about the pad's own 4 mm noise, and the touch removes a good
    # part of it (the contact lands near, not exactly at, the target)
    assert (before > 0).all() and (after < 0.7 * before).all()
    # the targets are on the unseen sides (the camera looks from +x, +y) the pad faces
    n = np.array(rec["normals"])
    assert (n[:, 0] + n[:, 1] < 0).all()


def test_exploring_comes_first_and_does_not_push_the_object(explored):
    tr = explored.trajectory
    phase = tr["phase"][:, 0]
    ex = np.flatnonzero(phase == EXPLORE)
    assert ex[0] == 0 and (np.diff(ex) == 1).all()  # one block at the start
    assert phase[ex[-1] + 1] == PHASES.index("reach")
    # the tick that ends exploring counts as explore and is recorded with the next phase
    assert explored.outcomes[0].ticks["explore"] == ex.size + 1
    obj = tr["object"][: ex[-1] + 1, 0]
    assert np.linalg.norm(obj - obj[0], axis=-1).max() < 0.005  # gentle touches


def test_the_reach_starts_back_over_the_object_with_the_hand_open(explored):
    # After the last touch the hand opens and goes back to where exploring began (the start
    # pose over the object), so the reach comes from above as it does without exploring.
    tr, robot = explored.trajectory, Robot()
    phase = tr["phase"][:, 0]
    first_reach = np.flatnonzero(phase == PHASES.index("reach"))[0]
    q = torch.as_tensor(tr["q"][[0, first_reach], 0], dtype=torch.float64)
    palm = robot.forward(q, jacobian=False).pos[:, robot.index("palm")[0]]
    assert float((palm[1] - palm[0]).norm()) < 0.01
    touched = tr["q"][:first_reach, 0, 7:]
    home = robot.home(like=q)[7:].numpy()
    assert np.abs(touched - home).max() > 0.5  # it explored with the hand in explore_hand
    assert np.abs(tr["q"][first_reach, 0, 7:] - home).max() < 0.06  # and reaches open


def test_the_camera_looks_again_after_exploring(explored, monkeypatch):
    # The gentle touch leaves the box where it was: the fresh look's centre is within
    # relook_moved of the estimate's, so the touched estimate is kept.
    moved = explored.outcomes[0].explore["moved"]
    assert 0.0 <= moved < 0.01 and explored.outcomes[0].explore["replaced"] is False
    # With relook_moved 0 any shift counts as a move: the row takes the fresh estimate (a
    # second estimate of the row, after the first look's).
    built = []
    original = GraspEpisodes._potential
    monkeypatch.setattr(
        GraspEpisodes,
        "_potential",
        lambda self, i, found: built.append(i) or original(self, i, found),
    )
    cfg = EpisodeConfig(shape_source="camera+explore", touches=1, relook_moved=0.0, **SHORT)
    spec = ObjectSpec("box", position=(0.55, 0.03), yaw=0.4)
    out = GraspEpisodes([spec], cfg, robot=Robot()).run().outcomes[0]
    assert out.explore["moved"] > 0 and out.explore["replaced"] is True and built == [0, 0]


def test_nothing_to_touch_is_a_camera_touch_episode():
    # No candidate lies 1 m above the table, so nothing qualifies: the episode does not explore
    # (the hand never takes explore_hand) and is the camera+touch episode, tick for tick.
    spec, robot = ObjectSpec("box", position=(0.55, 0.03), yaw=0.4), Robot()
    runs = {}
    for source in ("camera+touch", "camera+explore"):
        cfg = EpisodeConfig(shape_source=source, touches=2, explore_clearance=1.0, **SHORT)
        runs[source] = GraspEpisodes([spec], cfg, robot=robot).run()
    explore = runs["camera+explore"].outcomes[0].explore
    assert explore["targets"] == [] and explore["end_tick"] == 0
    assert runs["camera+explore"].outcomes[0].ticks["explore"] == 0
    np.testing.assert_array_equal(runs["camera+explore"].trajectory["q"],
                                  runs["camera+touch"].trajectory["q"])  # fmt: skip


def test_the_pad_filter_before_the_choice_explores_what_the_first_one_gave_up():
    # Mesh 000 (a flat, 7 cm object): the best few targets of the first look lie on its top,
    # which the exploring pad cannot face, and with their 2 cm separation they hide the sides
    # it could touch. Filtered after the choice (the default) nothing is touched; filtered
    # before it, the pad's targets compete and are touched (here with the integrated policy).
    spec = ObjectSpec("random_urdfs/000/000.urdf", position=(0.606224, 0.031754), yaw=1.31822)
    robot, got = Robot(), {}
    short = {k: v for k, v in SHORT.items() if k != "gp_max_points"}  # the episodes' own view
    for where, policy in (("after", "variance"), ("before", "integrated")):
        cfg = EpisodeConfig(shape_source="camera+explore", touches=2, touch_policy=policy,
                            explore_pad_filter=where, **short)  # fmt: skip
        with plain_camera_estimate():  # a first look whose best targets lie on the top
            got[where] = GraspEpisodes([spec], cfg, robot=robot, seeds=[21000]).run().outcomes[0]
    assert got["after"].explore["targets"] == [] and got["after"].ticks["explore"] == 0
    rec = got["before"].explore
    assert 1 <= len(rec["targets"]) <= 2 and got["before"].ticks["explore"] > 0
    n = np.array(rec["normals"])  # the pad faces (+x, +y): the targets face against it
    assert ((n[:, 0] + n[:, 1]) / np.sqrt(2) < -0.5).all()
    assert all(s > 0 for s in rec["scores"])  # mean variance reductions (m^2)
    with pytest.raises(InputDataError, match="explore_pad_filter"):
        EpisodeConfig(shape_source="camera+explore", explore_pad_filter="never")


def test_bad_touches():
    with pytest.raises(InputDataError, match="touches"):
        EpisodeConfig(shape_source="camera+explore", touches=-1)


def test_random_touches_are_drawn_per_episode(explored):
    # The random policy's target of an episode is its own: the same alone and beside another
    # episode (its generator draws only when it chooses), and not the variance policy's.
    cfg = EpisodeConfig(shape_source="camera+explore", touches=1, touch_policy="random", **SHORT)
    spec = ObjectSpec("box", position=(0.55, 0.03), yaw=0.4)
    mate = ObjectSpec("cylinder", position=(0.6, -0.05), yaw=0.0)
    robot = Robot()
    alone = GraspEpisodes([spec], cfg, robot=robot).run().outcomes[0].explore
    pair = GraspEpisodes([spec, mate], cfg, robot=robot, seeds=[0, 5]).run().outcomes[0].explore
    assert len(alone["targets"]) == 1
    assert alone["targets"] == pair["targets"] and alone["ticks"] == pair["ticks"]
    variance = explored.outcomes[0].explore["targets"][0]
    assert np.linalg.norm(np.array(alone["targets"][0]) - variance) > 0.01
    with pytest.raises(InputDataError, match="touch_policy"):
        EpisodeConfig(shape_source="camera+explore", touch_policy="greedy")


@pytest.mark.parametrize("sample", [True, False])
def test_pads_sampled_every_physics_step_feel_a_light_ball(sample):
    # A 0.1 kg ball rolls away from a touch's impulse within one control tick. Pads read every
    # physics step feel it and stop the arm there; read at the tick's end only, they felt
    # nothing while the tip pushed the ball centimetres on (then recorded a miss).
    cfg = EpisodeConfig(shape_source="camera+explore", touches=1, explore_sample=sample, **SHORT)
    spec = ObjectSpec("ball", position=(0.508169, 0.118875), yaw=3.109641)
    with plain_camera_estimate():  # the touch that pushes the ball was found on this look
        res = GraspEpisodes([spec], cfg, robot=Robot(), seeds=[149000]).run()
    phase, obj = res.trajectory["phase"][:, 0], res.trajectory["object"][:, 0]
    ex = np.flatnonzero(phase == EXPLORE)
    moved = np.linalg.norm(obj[ex] - obj[0], axis=-1).max()
    contacts = res.outcomes[0].explore["contacts"]
    if sample:
        assert contacts == [True] and moved < 0.005
    else:
        assert contacts == [False] and moved > 0.02


class _HandHeld:
    """Fault hook: the hand's joints are held where the home pose has them, every tick (as a
    finger the object blocks would be), so the hand never settles into ``explore_hand``."""

    def __init__(self, limit: int = 4000) -> None:
        self.ticks, self.limit = 0, limit

    def __call__(self, tick, scenes) -> None:
        import pybullet as pb

        self.ticks += 1
        if self.ticks > self.limit:  # a failure, not a test that never ends
            raise RuntimeError(f"the episode ran past {self.limit} ticks")
        s = scenes[0]
        for j in s.joint_ids[7:]:
            pb.resetJointState(s.robot_id, j, 0.0, physicsClientId=s.client)


def test_exploring_goes_on_when_the_hand_never_settles():
    """Waiting for the hand to settle before a touch ends after ``explore_ticks``: the
    episode touches and finishes instead of waiting for ever (mesh 153 did, seed 21)."""
    cfg = EpisodeConfig(shape_source="camera+explore", touches=2, explore_ticks=40, **SHORT)
    fault = _HandHeld()
    o = GraspEpisodes([ObjectSpec("box", position=(0.55, 0.03))], cfg, robot=Robot(),
                      fault=fault).run().outcomes[0]  # fmt: skip
    rec = o.explore
    assert rec is not None and "end_tick" in rec  # exploring ended, the grasp followed
    assert len(rec["targets"]) >= 1  # a touch began although the hand never settled
    assert rec["ticks"][0] > cfg.explore_ticks  # ... after the wait
    assert o.ticks["explore"] < 10 * cfg.explore_ticks
