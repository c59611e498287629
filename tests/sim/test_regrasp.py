"""Regrasp (docs/episodes.md): a lost grasp is retried from the refined estimate, and recorded."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

pb = pytest.importorskip("pybullet")

from tests.helpers import plain_camera_estimate  # noqa: E402
from torch_gpis.control.robot import Robot  # noqa: E402
from torch_gpis.errors import InputDataError  # noqa: E402
from torch_gpis.sim.episode import PHASES, EpisodeConfig, GraspEpisodes  # noqa: E402
from torch_gpis.sim.scene import ObjectSpec  # noqa: E402

SHORT = {"hold_time": 0.3, "max_reach_ticks": 60, "gp_max_points": 60, "retreat_time": 0.5}
RETREAT = PHASES.index("retreat")


class ForcedSlip:
    """Fault hook: once the object is 1 cm up, its friction is off for ``ticks`` ticks.

    The object slides out of the closed hand as in a slip and lands on the table; then its
    friction comes back. The episode learns of it only through the pads (the hook reads the
    object's pose, the episode does not).
    """

    def __init__(self, ticks: int = 40) -> None:
        self.tick: int | None = None
        self.ticks = ticks

    def __call__(self, tick, scenes) -> None:
        s = scenes[0]
        if self.tick is None:
            pos, _ = pb.getBasePositionAndOrientation(s.object_id, physicsClientId=s.client)
            if pos[2] > s.object_start[0][2] + 0.01:
                self.friction = pb.getDynamicsInfo(s.object_id, -1, physicsClientId=s.client)[1]
                pb.changeDynamics(s.object_id, -1, lateralFriction=0.0, physicsClientId=s.client)
                self.tick = tick
        elif tick == self.tick + self.ticks:
            pb.changeDynamics(s.object_id, -1, lateralFriction=self.friction,
                              physicsClientId=s.client)  # fmt: skip


@pytest.fixture(scope="module")
def slipped():
    # Friction off for 10 ticks: the box slides out and lands upright (how it lands is
    # chaotic in the physics settings; 15 ticks tip it over at 50 solver iterations).
    fault = ForcedSlip(ticks=10)
    cfg = EpisodeConfig(shape_source="camera+touch", attempts=3, site_regrasp=True, **SHORT)
    with plain_camera_estimate():  # the retreat's straight 6 cm was measured on this reach
        res = GraspEpisodes([ObjectSpec("box", position=(0.55, 0.0))], cfg, robot=Robot(),
                            fault=fault).run()  # fmt: skip
    return fault, res


def test_a_forced_slip_is_detected_and_regrasped(slipped):
    fault, res = slipped
    assert fault.tick is not None  # an attempt lifted the box 1 cm
    o = res.outcomes[0]
    lost = [a for a in o.attempts if a["reason"] == "lost the object during the lift"]
    assert len(lost) >= 1  # the slip was detected (through the pads) ...
    j = o.attempts.index(lost[0])
    assert j + 1 < len(o.attempts)  # ... and a regrasp followed
    first, second = o.attempts[j], o.attempts[j + 1]
    # The first attempt closed on the box: its pads pressed and its contacts entered the GP.
    assert first["pressed"] >= 2 and len(first["contacts"]) >= 2 and first["touches"] > 0
    assert all(len(p) == 3 for p in first["contacts"])
    assert first["ticks"]["lift"] > 0 and first["ticks"]["retreat"] > 0
    # The second attempt reached again and ends the episode with its outcome.
    assert second["attempt"] == first["attempt"] + 1
    assert o.attempts[-1]["reason"] == o.reason
    assert second["ticks"]["reach"] > 0
    # The 10 cm box is taller than ``site_max_height``: the first reach had no grasp sites,
    # the regrasp (``site_regrasp``) aims at sites near its top.
    assert first["sites"] is False and second["sites"] is True
    for phase in ("retreat", "reach"):
        assert o.ticks[phase] == sum(a["ticks"][phase] for a in o.attempts)
    assert o.touch_observations == sum(a["touches"] for a in o.attempts)
    json.dumps(o.attempts)  # JSON-ready
    # The retreat happened after the slip and before the second reach.
    phase = res.trajectory["phase"][:, 0]
    ret = np.flatnonzero(phase == RETREAT)
    ret = ret[ret > fault.tick]
    ret = ret[: np.flatnonzero(np.diff(ret) > 1)[0] + 1] if (np.diff(ret) > 1).any() else ret
    assert ret.size == first["ticks"]["retreat"] > 0  # the first retreat after the slip
    assert phase[ret[-1] + 1] == PHASES.index("reach")
    # ``retreat_up``: the hand went straight up by ``retreat_distance`` (the recorded joints
    # are the measured ones, a tick behind the command: the first reach tick closes the gap).
    robot = Robot()
    q = torch.as_tensor(res.trajectory["q"][:, 0])
    palm = robot.forward(q[ret[0] : ret[-1] + 2], jacobian=False).pos[:, robot.index("palm")[0]]
    move = palm - palm[0]
    assert float(move[-1, 2]) == pytest.approx(EpisodeConfig().retreat_distance, abs=5e-3)
    assert float(move[:, :2].norm(dim=-1).max()) < 5e-3


def test_a_lost_lift_sets_the_object_down_before_opening():
    """``set_down``: after the slip the hand first goes down with the grip held, then opens."""
    fault = ForcedSlip(ticks=15)
    cfg = EpisodeConfig(shape_source="camera+touch", attempts=2, set_down=True, **SHORT)
    res = GraspEpisodes([ObjectSpec("box", position=(0.55, 0.0))], cfg, robot=Robot(),
                        fault=fault).run()  # fmt: skip
    o = res.outcomes[0]
    assert fault.tick is not None
    first = next(a for a in o.attempts if a["reason"] == "lost the object during the lift")
    drop = first["set_down"]
    # The forced slip fires 1 cm up, and the pads need a few ticks to tell.
    assert drop is not None and 0.005 <= drop < cfg.lift_height
    phase, q = res.trajectory["phase"][:, 0], res.trajectory["q"][:, 0]
    ret = np.flatnonzero(phase == RETREAT)
    ret = ret[ret > fault.tick]
    ret = ret[: np.flatnonzero(np.diff(ret) > 1)[0] + 1] if (np.diff(ret) > 1).any() else ret
    n = math.ceil(round(cfg.lift_time / cfg.control_dt) * drop / cfg.lift_height)
    robot = Robot()
    palm = robot.forward(torch.as_tensor(q), jacobian=False).pos[:, robot.index("palm")[0], 2]
    lift = np.flatnonzero(phase == PHASES.index("lift"))
    start = lift[lift <= ret[0]][0] - 1  # the grasp pose, at rest before the first lift
    before, down = ret[0] - 1, ret[:n]
    # Back down to ``set_down_margin`` above the grasp pose (the lowest point of the retreat,
    # which then backs off upwards), with the grip held: the fingers do not open while the
    # hand goes down (their measured joints may give a little where the object they hold
    # meets the table).
    assert float(palm[before] - palm[start]) > drop  # it had risen (still rising: more)
    lowest = float(palm[ret].min() - palm[start])
    assert lowest == pytest.approx(cfg.set_down_margin, abs=4e-3)
    home = robot.home().numpy()[7:]
    closed = np.abs(q[before, 7:] - home).sum()
    assert np.abs(q[down, 7:] - home).sum(-1).min() > 0.8 * closed
    # Then the fingers open to the start posture while the hand backs off.
    assert ret.size > n
    assert np.abs(q[ret[-1], 7:] - home).sum() < 0.5 * np.abs(q[before, 7:] - home).sum()
    assert float(palm[ret[-1]] - palm[ret].min()) > 0.01


def test_set_down_margin_must_not_be_negative():
    with pytest.raises(InputDataError, match="set_down_margin"):
        EpisodeConfig(set_down_margin=-0.01)


def test_attempts_default_by_source_and_bad_value():
    assert EpisodeConfig(shape_source="camera+touch").max_attempts == 3
    assert EpisodeConfig(shape_source="parametric").max_attempts == 3
    assert EpisodeConfig(shape_source="parametric", attempts=1).max_attempts == 1
    assert EpisodeConfig(shape_source="parametric", attempts=2).max_attempts == 2
    with pytest.raises(InputDataError, match="attempts"):
        EpisodeConfig(attempts=0)


@pytest.mark.parametrize(
    ("argv", "option"),
    [(["grasp", "--attempts", "0"], "--attempts"), (["grasp", "--touches", "-1"], "--touches"),
     (["evaluate", "--attempts", "x"], "--attempts"), (["demo", "--attempts", "0"], "--attempts"),
     (["demo", "--explore-touches", "-2"], "--explore-touches")],
)  # fmt: skip
def test_bad_attempts_or_touches_are_usage_errors(argv, option, tmp_path, capsys):
    from torch_gpis.cli import main

    with pytest.raises(SystemExit) as exc:
        main([*argv, "--out", str(tmp_path / "out")])
    assert exc.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"torch-gpis {argv[0]}: error: argument {option}")


def test_evaluate_passes_attempts_and_touches_to_the_episodes():
    from torch_gpis.cli import build_parser
    from torch_gpis.evaluation import make_specs
    from torch_gpis.experiments.grasp import episode_options
    from torch_gpis.sim.batch import _shared_settings

    args = build_parser("evaluate").parse_args(["evaluate", "--attempts", "2", "--touches", "3"])
    assert episode_options(args) == {"attempts": 2, "touches": 3}
    assert episode_options(build_parser("evaluate").parse_args(["evaluate"])) == {}
    specs = make_specs(["box"], 2, ["camera+explore"], 1, ((0.45, 0.65), (-0.1, 0.1)),
                       extra=episode_options(args))  # fmt: skip
    eps = [s.to_dict() for s in specs]
    assert _shared_settings(eps) == {"attempts": 2, "touches": 3}
    eps[1]["extra"] = {"attempts": 1}
    with pytest.raises(InputDataError, match="attempts"):
        _shared_settings(eps)


class _Looks(GraspEpisodes):
    """Records every second look: the estimate's centre and where the object really is."""

    looks: list

    def _look_again(self, b, i):
        found = super()._look_again(b, i)
        pos, _ = self.envs[b].scene.object_pose()
        self.looks.append((found, np.asarray(pos)))
        return found


def _slip_and_look(source: str):
    """A forced slip of the box with two attempts; the episodes keep their second looks."""
    fault = ForcedSlip(ticks=10)  # as `slipped`: the box lands upright on the table
    cfg = EpisodeConfig(shape_source=source, attempts=2, **SHORT)
    ep = _Looks([ObjectSpec("box", position=(0.55, 0.0))], cfg, robot=Robot(), fault=fault)
    ep.looks = []
    return fault, ep, ep.run().outcomes[0]


def test_a_lost_lift_looks_again_and_reaches_on_the_fresh_estimate():
    _, ep, o = _slip_and_look("camera+touch")
    assert o.attempts[0]["reason"] == "lost the object during the lift"
    assert len(ep.looks) == 1  # one lost lift, one second look
    found, pos = ep.looks[0]
    assert found is not None
    # the fresh estimate is centred on the box where it lies now, and it is the
    # estimate the second attempt reached on
    assert np.linalg.norm(found.center.numpy()[:2] - pos[:2]) < 0.02
    assert np.allclose(ep.centers[0].numpy(), found.center.numpy())
    # on by default, also with record_data (which records the fresh look); off with relook=False
    assert EpisodeConfig(shape_source="camera+touch", record_data=True).relooks
    assert not EpisodeConfig(shape_source="camera+touch", relook=False).relooks
    assert EpisodeConfig(shape_source="camera+touch").relooks


def test_a_recorded_relook_rebuilds_the_gp_and_the_scorer_inputs_of_the_last_lift(tmp_path):
    """With ``record_data`` a lost lift still looks again, and the arrays record that look: the
    GP rebuilt from them is the one the second lift used, and so are the scorer's inputs."""
    from torch_gpis.control.grasp_scorer import GraspScorer, feature_names, grasp_features
    from torch_gpis.evaluation.episode_gp import episode_posterior

    torch.manual_seed(0)
    model = GraspScorer(feature_names(), hidden=8, threshold=0.0).eval()  # accepts every grasp
    model.save(tmp_path / "accept.pt")
    fault = ForcedSlip(ticks=10)
    cfg = EpisodeConfig(shape_source="camera+touch", attempts=2, record_data=True,
                        scorer=str(tmp_path / "accept.pt"), **SHORT)  # fmt: skip
    ep = _Looks([ObjectSpec("box", position=(0.55, 0.0))], cfg, robot=Robot(), fault=fault)
    ep.looks = []
    res = ep.run()
    o, data = res.outcomes[0], res.data[0]
    assert o.attempts[0]["reason"] == "lost the object during the lift" and len(ep.looks) == 1
    found, pos = ep.looks[0]
    assert data["relook_tick"] > 0 and data["relook_cam_points"].shape[0] > 20
    np.testing.assert_allclose(data["relook_gp_center"], found.center.numpy(), atol=1e-6)
    assert np.linalg.norm(data["relook_gp_center"][:2] - pos[:2]) < 0.02  # where it lies now
    n_touch, n_free = int(data["relook_touch_start"]), int(data["relook_free_start"])
    assert 0 < n_touch < data["touch_points"].shape[0]  # touches before and after the look
    assert (data["touch_tick"][n_touch:] >= data["relook_tick"]).all()
    assert (data["touch_tick"][:n_touch] <= data["relook_tick"]).all()
    assert 0 <= n_free <= data["free_points"].shape[0]
    assert (np.diff(data["free_tick"]) >= 0).all()  # the episode's tick, across attempts
    # the rebuilt GP is the second lift's: its value at the lift-off contacts is the live one
    m = data["lift_mask"]
    assert m.sum() >= 2
    x = torch.from_numpy(data["lift_points"]).double()[None]
    live = torch.from_numpy(data["lift_f"][m]).double()
    with torch.no_grad():
        f = episode_posterior(data).mean(x)[0, m]
        first = episode_posterior({**data, "relook_tick": np.array(-1)}).mean(x)[0, m]
    torch.testing.assert_close(f, live, atol=1e-4, rtol=1e-4)
    assert (first - live).abs().max() > 1e-3  # the first look's GP is another one
    # the scorer's inputs from the arrays (as a GraspDataset item gives them) score the second
    # closing as the live pre-lift check did
    inputs = {k: torch.from_numpy(np.asarray(v))[None] for k, v in data.items()}
    inputs["epsilon"] = torch.tensor([o.attempts[-1]["epsilon"]], dtype=torch.float32)
    inputs["touch_observations"] = torch.tensor([float(o.touch_observations)])
    score = float(model.score(inputs)[0])
    assert score == pytest.approx(o.attempts[-1]["score"], abs=1e-6)
    stale = {k: v for k, v in inputs.items() if not k.startswith("relook_")}
    assert not torch.equal(grasp_features(stale)[0], grasp_features(inputs)[0])
    # every lift is recorded with its own pre-lift inputs and whether it held: the lost first
    # lift scores (and features) as the live check had it, on the first look's estimate
    np.testing.assert_array_equal(data["lifts_attempt"], [1, 2])
    np.testing.assert_array_equal(data["lifts_held"], [False, o.success])
    lifts = {k[len("lifts_"):]: torch.from_numpy(v) for k, v in data.items()
             if k.startswith("lifts_")}  # fmt: skip
    scores = model.score(lifts)
    for j in range(2):
        assert float(scores[j]) == pytest.approx(o.attempts[j]["score"], abs=1e-6)
    torch.testing.assert_close(grasp_features(lifts)[0][1], grasp_features(inputs)[0][0])
    np.testing.assert_allclose(data["lifts_gp_center"][0], data["gp_center"], atol=1e-6)
    np.testing.assert_allclose(data["lifts_gp_center"][1], data["relook_gp_center"], atol=1e-6)
    # recording changes nothing the episode does: the same attempts without it
    plain = GraspEpisodes([ObjectSpec("box", position=(0.55, 0.0))],
                          replace(cfg, record_data=False), robot=Robot(),
                          fault=ForcedSlip(ticks=10)).run().outcomes[0]  # fmt: skip
    assert plain.success == o.success and len(plain.attempts) == len(o.attempts)
    for a, b in zip(plain.attempts, o.attempts, strict=True):
        assert (a["reason"], a["ticks"], a["touches"]) == (b["reason"], b["ticks"], b["touches"])
        np.testing.assert_allclose(a["contacts"], b["contacts"], atol=1e-9)


def test_parametric_regrasps_a_lost_lift_on_a_fresh_fit():
    """The baseline retries too: after the forced slip it fits its class to a fresh look."""
    fault, ep, o = _slip_and_look("parametric")
    assert fault.tick is not None
    assert [a["reason"] for a in o.attempts][:1] == ["lost the object during the lift"]
    assert o.attempts[0]["set_down"] is None  # off by default
    assert len(o.attempts) == 2 and o.attempts[1]["ticks"]["reach"] > 0
    assert len(ep.looks) == 1
    found, pos = ep.looks[0]
    # a box fitted where the box lies now; the second reach aimed at it
    assert np.linalg.norm(found.center.numpy()[0, :2] - pos[:2]) < 0.02
    assert np.allclose(ep.approach[0].numpy(), found.center.numpy()[0])
    # the object moved since the first look: the second reach does not take that for a
    # touch (the baseline's motion check is relative to the latest look)
    assert o.attempts[1]["ticks"]["reach"] > 1


class _Whisked(_Looks):
    """The first closing finds nothing: the box is moved 8 cm aside as the closing starts."""

    def _start_close(self, i, b, q_cmd, q_meas):
        env = self.envs[b]
        if env.attempt == 1 and not self.looks:
            s = env.scene
            pos, orn = s.object_pose()
            pb.resetBasePositionAndOrientation(s.object_id, pos + np.array([0.0, 0.08, 0.0]), orn,
                                               physicsClientId=s.client)  # fmt: skip
        super()._start_close(i, b, q_cmd, q_meas)


def _whisked(source: str):
    """The box moved aside as the first closing starts; returns the episode and its look."""
    cfg = EpisodeConfig(shape_source=source, attempts=2, **SHORT)
    ep = _Whisked([ObjectSpec("box", position=(0.55, 0.0))], cfg, robot=Robot())
    ep.looks = []
    o = ep.run().outcomes[0]
    assert o.attempts[0]["reason"] == "no finger pressed"
    assert len(ep.looks) == 1
    found, pos = ep.looks[0]
    assert pos[1] > 0.05  # far from the first look (moved, and maybe pushed on)
    return ep, found, pos


def test_parametric_looks_again_after_a_closing_that_pressed_nothing():
    """A fitted shape learns nothing from a failed closing: the baseline refits to a new look."""
    ep, found, pos = _whisked("parametric")
    assert np.linalg.norm(found.center.numpy()[0, :2] - pos[:2]) < 0.02
    assert np.allclose(ep.approach[0].numpy(), found.center.numpy()[0])


def test_a_gp_source_takes_a_fresh_look_only_when_the_object_moved():
    """After a closing that pressed nothing the camera looks again; a moved object's fresh
    estimate replaces the refined one, an unmoved one's does not (``relook_moved``)."""
    ep, found, pos = _whisked("camera+touch")
    assert np.linalg.norm(found.center.numpy()[:2] - pos[:2]) < 0.02
    assert np.allclose(ep.centers[0].numpy(), found.center.numpy())  # the fresh estimate
    with pytest.raises(InputDataError, match="relook_moved"):
        EpisodeConfig(relook_moved=-0.01)


class _Unmoved(_Looks):
    """A first closing that presses nothing on a box that stays put: every finger's pressure
    is hidden from the episode during its first closing."""

    def _closing_failed(self, env, rd, passed, potential=None, i=0):
        if env.attempt == 1:
            passed = torch.zeros_like(passed)
        return super()._closing_failed(env, rd, passed, potential, i)


def test_a_gp_source_keeps_its_refined_estimate_when_the_object_stayed():
    cfg = EpisodeConfig(shape_source="camera+touch", attempts=2, **SHORT)
    ep = _Unmoved([ObjectSpec("box", position=(0.55, 0.0))], cfg, robot=Robot())
    ep.looks = []
    first = []
    orig = ep._restart

    def restart(b, i, potential):
        first.append(ep.centers[i].clone())
        return orig(b, i, potential)

    ep._restart = restart
    with plain_camera_estimate():  # a first closing that presses nothing and leaves the box
        o = ep.run().outcomes[0]
    assert o.attempts[0]["reason"] == "no finger pressed"
    assert len(ep.looks) == 1
    found, pos = ep.looks[0]
    assert found is not None
    moved = float((found.center - first[0]).norm())
    assert moved <= cfg.relook_moved  # the camera saw the box where it was ...
    assert torch.equal(ep.centers[0], first[0])  # ... so the refined estimate was kept


@pytest.mark.parametrize("up", [True, False])
def test_the_retreat_goes_straight_up_or_away_from_the_centre(up):
    """``retreat_up``: the back-off direction is vertical, whatever side the hand came from."""
    cfg = EpisodeConfig(shape_source="camera+touch", retreat_up=up, **SHORT)
    ge = GraspEpisodes([ObjectSpec("box", position=(0.55, 0.0))], cfg, robot=Robot())
    ge._open()
    try:
        q = ge.q_cmd.clone()
        ge.approach[0] = ge._hand_points(q[0])[0] - torch.tensor([0.1, 0.05, 0.05]).to(q)
        ge._open_and_back_off(0, ge.q_cmd, q)
        direction = ge.envs[0].retreat[1]
        want = torch.tensor([0.0, 0.0, 1.0]) if up else torch.tensor([0.1, 0.05, 0.05])
        torch.testing.assert_close(direction, (want / want.norm()).to(direction))
    finally:
        ge.envs[0].scene.close()
