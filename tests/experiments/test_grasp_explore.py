"""``torch-gpis grasp --shape-source camera+explore`` writes the estimate's picture."""

from __future__ import annotations

import functools
import json

import pytest

pytest.importorskip("pybullet")
pytest.importorskip("matplotlib")

from torch_gpis.cli import main  # noqa: E402
from torch_gpis.evaluation import explore_plot  # noqa: E402
from torch_gpis.sim import episode  # noqa: E402

# the grasp after the one touch is cut short: this is about the outputs
SHORT = {"hold_time": 0.1, "max_reach_ticks": 5, "max_close_ticks": 5, "lift_time": 0.1,
         "lift_height": 0.01, "gp_max_points": 80}  # fmt: skip


def test_grasp_writes_the_estimate_before_and_after_exploring(tmp_path, monkeypatch):
    monkeypatch.setattr(episode, "EpisodeConfig",
                        functools.partial(episode.EpisodeConfig, **SHORT))  # fmt: skip
    # coarser slices: the posterior variance on 4 x 60^2 points is most of this test's time
    coarse = functools.partial(explore_plot.plot_exploration, resolution=24)
    monkeypatch.setattr(explore_plot, "plot_exploration", coarse)
    out = tmp_path / "out"
    argv = ["grasp", "--shape-source", "camera+explore", "--touches", "1", "--attempts", "1",
            "--touch-policy", "random", "--position", "0.55", "0.03", "--yaw", "0.4",
            "--out", str(out)]  # fmt: skip
    main(argv)
    png = out / "estimate_0.png"
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 20_000
    ep = json.loads((out / "summary.json").read_text())["episodes"][0]
    assert len(ep["explore"]["targets"]) == 1 and len(ep["explore"]["ticks"]) == 1
    assert ep["explore"]["end_tick"] > ep["explore"]["ticks"][0]
