"""camera+touch grasps objects it was not tuned on (issue: grasp objects it has never seen).

One batch of five episodes (one controller call per tick for all of them): the box and the can
at two placements each that no tuning run used (the tuning used ``torch-gpis evaluate
--base-seed 1`` and the default placement), and one object of the development set
(pybullet_data's ``random_urdfs``), all from the class-free camera GP plus touch.
"""

from __future__ import annotations

import pytest

pytest.importorskip("pybullet")

from torch_gpis.control.robot import Robot  # noqa: E402
from torch_gpis.sim.episode import EpisodeConfig, GraspEpisodes  # noqa: E402
from torch_gpis.sim.scene import ObjectSpec  # noqa: E402

PLACEMENTS = [
    ("box", (0.60, 0.08), 0.9),
    ("box", (0.48, -0.10), -2.0),
    ("cylinder", (0.58, -0.12), 0.0),
    ("cylinder", (0.50, 0.10), 0.0),
    ("random_urdfs/017/017.urdf", (0.56, 0.03), 1.1),
]
# Known failures (strict: a fix makes them pass and the marker must then go). Outcomes are
# deterministic for a thread count but sensitive to round-off. None now: the box of row 1 (the
# pads kept pressure through the lift while it stayed on the table) lifts since the reach
# starts over the object (``start_over``).
KNOWN: dict[int, str] = {}


@pytest.fixture(scope="module")
def outcomes():
    specs = [ObjectSpec(k, position=p, yaw=y) for k, p, y in PLACEMENTS]
    cfg = EpisodeConfig(shape_source="camera+touch", hold_time=1.0)
    return GraspEpisodes(specs, cfg, robot=Robot(), seeds=[7, 8, 9, 10, 11]).run().outcomes


@pytest.mark.slow
@pytest.mark.parametrize(
    "row",
    [
        pytest.param(k, marks=pytest.mark.xfail(strict=True, reason=KNOWN[k])) if k in KNOWN else k
        for k in range(len(PLACEMENTS))
    ],
)
def test_camera_touch_lifts_an_object_it_was_not_tuned_on(outcomes, row):
    o = outcomes[row]
    assert o.success, f"{PLACEMENTS[row]}: {o.reason}"
    assert o.lift >= 0.08 and o.touch_observations > 0
