"""An episode with grasp sites (EpisodeConfig.grasp_site): the reach ends beside a flat box."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

pytest.importorskip("pybullet")

from torch_gpis.control.robot import TIPS, Robot  # noqa: E402
from torch_gpis.sim.episode import REACH, EpisodeConfig, GraspEpisodes  # noqa: E402
from torch_gpis.sim.scene import ObjectSpec  # noqa: E402


def test_camera_touch_reach_ends_beside_a_flat_box_across_its_width():
    robot = Robot()
    yaw, size, xy = 0.3, (0.12, 0.07, 0.03), np.array([0.55, 0.02])
    spec = ObjectSpec("box", position=tuple(xy), yaw=yaw, size=size)
    cfg = EpisodeConfig(shape_source="camera+touch", grasp_site=True, attempts=1, hold_time=0.2,
                        lift_time=0.5, lift_height=0.03)  # fmt: skip
    res = GraspEpisodes([spec], cfg, robot=robot).run()
    o = res.outcomes[0]
    assert o.success, o.reason
    phase = res.trajectory["phase"][:, 0]
    t = int(np.argmax(phase != REACH))  # the first tick after the reach
    assert 0 < t < cfg.max_reach_ticks  # converged on the sites, not out of time
    q = torch.as_tensor(res.trajectory["q"][t, 0])[None]
    tips = robot.forward(q, jacobian=False).pos[0, robot.index(*TIPS)].numpy()
    assert tips[:, 2].max() < size[2]  # beside the box, below its top face (3 cm)
    minor = np.array([-math.sin(yaw), math.cos(yaw)])  # the box's 7 cm axis
    across = (tips[:, :2] - xy) @ minor
    # The thumb (f3) on one side, both fingers on the other, each outside the box's face.
    assert across[2] * across[0] < 0 and across[2] * across[1] < 0
    assert np.abs(across).min() > size[1] / 2


def test_grasp_sites_default_on_for_the_touch_sources_only():
    for source in ("camera+touch", "camera+explore"):
        assert EpisodeConfig(shape_source=source).uses_grasp_sites
        assert not EpisodeConfig(shape_source=source, grasp_site=False).uses_grasp_sites
    for source in ("parametric", "camera"):
        assert not EpisodeConfig(shape_source=source).uses_grasp_sites
        assert EpisodeConfig(shape_source=source, grasp_site=True).uses_grasp_sites
