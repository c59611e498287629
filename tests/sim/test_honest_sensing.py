"""The GP shape sources never read the object's class, pose, size or mesh (issue: honest sensing).

A :class:`LockedSpec` raises on any read of its fields once locked. Scenes are built (the
simulator places the object, which needs the spec) and then every spec is locked before the
episodes run: a GP source completes its episodes, while the ``parametric`` baseline, which is
told the true class, trips the lock (so the test can fail).
"""

from __future__ import annotations

import pytest

pytest.importorskip("pybullet")

from torch_gpis.control.robot import Robot  # noqa: E402
from torch_gpis.sim.episode import EpisodeConfig, GraspEpisodes  # noqa: E402
from torch_gpis.sim.scene import ObjectSpec  # noqa: E402

FIELDS = {"kind", "position", "yaw", "size", "mass", "friction", "is_primitive", "height"}


class GroundTruthRead(AssertionError):
    """A shape source read the object's spec."""


class LockedSpec(ObjectSpec):
    """An ObjectSpec whose fields raise once :meth:`lock` was called."""

    def lock(self) -> None:
        object.__setattr__(self, "_locked", True)

    def __getattribute__(self, name):
        if name in FIELDS and object.__getattribute__(self, "__dict__").get("_locked"):
            raise GroundTruthRead(f"the episode read ObjectSpec.{name}")
        return object.__getattribute__(self, name)


SHORT = {"hold_time": 0.2, "max_reach_ticks": 40, "lift_time": 0.5, "lift_height": 0.02}


def _locked_run(source: str, **kw):
    specs = [LockedSpec("box", position=(0.55, 0.02), yaw=0.3)]
    ep = GraspEpisodes(specs, EpisodeConfig(shape_source=source, **SHORT, **kw), robot=Robot())
    for s in specs:
        s.lock()
    return ep.run()


@pytest.mark.parametrize("grasp_site", [False, True])
def test_gp_source_never_reads_the_object_spec(grasp_site):
    # The grasp sites are chosen from the estimate alone.
    res = _locked_run("camera+touch", grasp_site=grasp_site)
    o = res.outcomes[0]
    # The episode ran its phases (no perception failure) and kept its labels for the record.
    assert o.reason is None or "perception" not in o.reason
    assert o.ticks["reach"] > 0 and o.object == "box" and o.position == [0.55, 0.02]


def test_parametric_baseline_reads_the_class_and_trips_the_lock():
    with pytest.raises(GroundTruthRead, match="kind|is_primitive"):
        _locked_run("parametric")
