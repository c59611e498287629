"""Uncertainty-aware fingertips in the episodes (``EpisodeConfig.tip_variance``)."""

import pytest

pytest.importorskip("pybullet")

import torch  # noqa: E402

from torch_gpis.control.controller import ReachGraspController  # noqa: E402
from torch_gpis.errors import InputDataError  # noqa: E402
from torch_gpis.evaluation import EpisodeSpec  # noqa: E402
from torch_gpis.sim.batch import run_episode_records  # noqa: E402
from torch_gpis.sim.episode import EpisodeConfig  # noqa: E402

SHORT = {"hold_time": 0.2, "lift_time": 0.3, "lift_height": 0.02, "max_reach_ticks": 30,
         "gp_max_points": 30, "attempts": 1}  # fmt: skip


def _without_wall(r: dict) -> dict:
    return {k: v for k, v in r.items() if k != "wall_time"}


def _spy(monkeypatch) -> list:
    """Record the ``tip_scale`` of every controller step (None when not given)."""
    seen = []
    step = ReachGraspController.step

    def spy(self, *args, **kwargs):
        seen.append(kwargs.get("tip_scale"))
        return step(self, *args, **kwargs)

    monkeypatch.setattr(ReachGraspController, "step", spy)
    return seen


def test_tip_variance_scales_gp_tips_and_keeps_rows_independent(monkeypatch):
    # A GP source: every reaching step gets factors in (0, 1], some well below 1 (the tips
    # start far from the data, where the posterior is unsure); the records stay the ones each
    # episode has alone (one variance call per tick, each row on its own posterior).
    seen = _spy(monkeypatch)
    eps = [
        EpisodeSpec("ball", (0.55, 0.05), 0.0, "camera+touch", 3).to_dict(),
        EpisodeSpec("box", (0.5, -0.1), 0.4, "camera+touch", 4).to_dict(),
    ]
    config = {**SHORT, "tip_variance": True}
    one = run_episode_records(eps, config=config, slots=1)
    assert seen and all(s is not None for s in seen)
    scales = torch.cat([s.flatten() for s in seen])
    assert float(scales.min()) > 0 and float(scales.max()) <= 1
    assert float(scales.min()) < 0.5
    two = run_episode_records(eps, config=config, slots=2)
    assert [_without_wall(r) for r in two] == [_without_wall(r) for r in one]
    # The factor changes the reach: off, the same episodes step differently.
    seen.clear()
    off = run_episode_records(eps, config=SHORT, slots=2)
    assert all(s is None for s in seen)
    assert [r["final_pressure"] for r in off] != [r["final_pressure"] for r in two]


def test_tip_variance_leaves_the_parametric_source_alone(monkeypatch):
    seen = _spy(monkeypatch)
    ep = [EpisodeSpec("ball", (0.55, 0.05), 0.0, "parametric", 3).to_dict()]
    config = {"hold_time": 0.3, "lift_time": 0.5, "lift_height": 0.03}
    on = run_episode_records(ep, config={**config, "tip_variance": True})
    assert seen and all(s is None for s in seen)
    off = run_episode_records(ep, config=config)
    assert _without_wall(on[0]) == _without_wall(off[0])


def test_tip_variance_scale_must_be_positive():
    for bad in (0.0, -0.01, float("nan")):
        with pytest.raises(InputDataError, match="tip_variance_scale"):
            EpisodeConfig(shape_source="camera+touch", tip_variance_scale=bad)
