"""The before/after picture of an exploring episode's estimate."""

from __future__ import annotations

import pytest

pytest.importorskip("matplotlib")

from tests.evaluation.test_explore_prefix import _episode  # noqa: E402
from torch_gpis.evaluation.explore_plot import caption, plot_exploration  # noqa: E402


def test_the_picture_is_written(tmp_path):
    data, explore = _episode()
    explore["targets"] = data["touch_points"][[0, 2, 4]].tolist()
    path = plot_exploration(data, explore, tmp_path / "estimate.png", resolution=12)
    head = path.read_bytes()[:8]
    assert head == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 20_000


def test_the_picture_says_when_the_reach_took_a_fresh_look(tmp_path):
    # After a look that found the object moved, the estimate drawn is not the grasped one.
    data, explore = _episode()
    assert caption({**explore, "moved": 0.004, "replaced": False}) is None
    assert caption({**explore, "moved": None}) is None
    text = caption({**explore, "moved": 0.031, "replaced": True})
    assert "3.1 cm" in text and "not the one after the touches" in text
    path = plot_exploration(data, {**explore, "moved": 0.031, "replaced": True},
                            tmp_path / "estimate.png", resolution=12)  # fmt: skip
    assert path.stat().st_size > 20_000
