"""The estimate after the first k touches of a recorded camera+explore episode."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torch_gpis.control.touch_targets import fibonacci_sphere
from torch_gpis.errors import InputDataError
from torch_gpis.evaluation.episode_gp import episode_posterior, explore_prefix


def _episode() -> tuple[dict, dict]:
    """A ball seen from +x, touched 3 times (6 contacts, 2 misses), then reached (1 contact)."""
    u = fibonacci_sphere(60).numpy()
    u = u[u[:, 0] > 0.2]
    c = np.array([0.55, 0.0, 0.1])
    n = u.shape[0]
    ticks = np.array([5, 6, 12, 13, 20, 21, 30])  # the last one is the reach's
    back = fibonacci_sphere(7).numpy() * np.array([-1.0, 1.0, 1.0])
    data = {
        "cam_points": c + 0.05 * u, "cam_normals": u, "cam_point_noise": np.full(n, 1e-6),
        "cam_normal_noise": np.tile(1e-4 * np.eye(3), (n, 1, 1)), "cam_values": np.zeros(n),
        "cam_normal_mask": np.ones(n, dtype=bool), "gp_prior_points": c + 0.05 * u,
        "gp_hyper": np.array([0.04, 1.0, 20.0]), "gp_center": c, "gp_radius": np.array(0.08),
        "touch_points": c + 0.05 * back, "touch_normals": back, "touch_pad": np.zeros(7, int),
        "touch_tick": ticks, "touch_point_noise": np.full(7, 1e-5),
        "touch_normal_noise": np.full(7, 1e-3),
        "free_points": c + np.array([[-0.09, 0.0, 0.0], [0.0, -0.09, 0.0]]),
        "free_values": np.full(2, 0.1), "free_point_noise": np.full(2, 1e-4),
        "free_tick": np.array([15, 25]),
    }  # fmt: skip
    return data, {"ticks": [4, 10, 18], "end_tick": 22}


def test_the_prefix_keeps_exactly_the_first_k_touches():
    data, explore = _episode()
    counts = [
        (explore_prefix(data, explore, k)["touch_points"].shape[0],
         explore_prefix(data, explore, k)["free_points"].shape[0])
        for k in range(6)
    ]  # fmt: skip
    # touch 1: contacts at ticks 5, 6; touch 2: 12, 13 and the miss at 15; touch 3: 20, 21;
    # the miss at 25 and the contact at 30 come after exploring (the reach's)
    assert counts == [(0, 0), (2, 0), (4, 1), (6, 1), (6, 1), (6, 1)]
    cut = explore_prefix(data, explore, 2)
    np.testing.assert_array_equal(cut["touch_tick"], [5, 6, 12, 13])
    np.testing.assert_array_equal(cut["touch_normal_noise"], data["touch_normal_noise"][:4])
    np.testing.assert_array_equal(cut["free_points"], data["free_points"][:1])
    assert cut["cam_points"] is data["cam_points"]
    # the rebuilt estimates: no touch is the first look; every touch teaches the unseen side
    x = torch.tensor(data["touch_points"][None])
    first = episode_posterior({**data, "touch_points": data["touch_points"][:0],
                               "free_points": data["free_points"][:0]})  # fmt: skip
    torch.testing.assert_close(episode_posterior(explore_prefix(data, explore, 0)).mean(x),
                               first.mean(x))  # fmt: skip
    var = [float(episode_posterior(explore_prefix(data, explore, k)).variance(x)[0, :6].sum())
           for k in range(4)]  # fmt: skip
    assert var[0] > var[1] > var[2] > var[3]


def test_bad_prefix_input():
    data, explore = _episode()
    with pytest.raises(InputDataError, match="`k`"):
        explore_prefix(data, explore, -1)
    with pytest.raises(InputDataError, match="ticks"):
        explore_prefix(data, {"targets": []}, 1)
