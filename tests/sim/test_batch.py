import os
import subprocess
import sys

import pytest
import torch

pytest.importorskip("pybullet")

from torch_gpis.errors import InputDataError  # noqa: E402
from torch_gpis.evaluation import EpisodeSpec  # noqa: E402
from torch_gpis.sim.batch import run_episode_records  # noqa: E402
from torch_gpis.sim.episode import _rows_gram, _rows_mT  # noqa: E402


def test_outcome_does_not_depend_on_batch_mates():
    a = EpisodeSpec("ball", (0.55, 0.05), 0.0, "parametric", 3).to_dict()
    b = EpisodeSpec("box", (0.5, -0.1), 0.4, "parametric", 4).to_dict()
    together = run_episode_records([a, b])
    alone = run_episode_records([a])
    assert len(together) == 2 and len(alone) == 1
    for key in ("success", "failure_reason", "ticks", "contact_count"):
        assert together[0][key] == alone[0][key]
    assert together[0]["final_pressure"] == pytest.approx(alone[0]["final_pressure"], rel=1e-6)
    assert together[0]["success"]  # the ball at the middle of the table is grasped


def test_batch_must_share_a_shape_source():
    a = EpisodeSpec("ball", (0.55, 0.0), 0.0, "parametric", 0).to_dict()
    b = EpisodeSpec("ball", (0.55, 0.0), 0.0, "camera", 0).to_dict()
    with pytest.raises(InputDataError, match="shape source"):
        run_episode_records([a, b])


def _record_without_wall(r: dict) -> dict:
    return {k: v for k, v in r.items() if k != "wall_time"}


@pytest.mark.parametrize(
    ("source", "config", "n"),
    [
        ("parametric", {"hold_time": 0.3, "lift_time": 0.5, "lift_height": 0.03}, 4),
        # a small GP, a short reach: three episodes keep the test quick
        ("camera+touch", {"hold_time": 0.2, "lift_time": 0.3, "lift_height": 0.02,
                          "max_reach_ticks": 30, "gp_max_points": 30, "attempts": 1}, 3),
    ],
)  # fmt: skip
def test_continuous_batching_gives_every_episode_the_outcome_it_has_alone(source, config, n):
    # The episodes on one slot (one after the other) and on n - 1 slots (the last takes the
    # slot of whichever ends first, next to batch mates in other phases): the records are
    # identical to the last bit, in queue order, and each arrives through on_result.
    eps = [
        EpisodeSpec("ball", (0.55, 0.05), 0.0, source, 3).to_dict(),
        EpisodeSpec("box", (0.5, -0.1), 0.4, source, 4).to_dict(),
        EpisodeSpec("cylinder", (0.6, 0.1), 0.2, source, 5).to_dict(),
        EpisodeSpec("box", (0.55, 0.0), 1.0, source, 6).to_dict(),
    ][:n]
    one = run_episode_records(eps, config=config, slots=1)
    streamed = {}
    more = run_episode_records(eps, config=config, slots=n - 1,
                               on_result=lambda k, r: streamed.setdefault(k, r))  # fmt: skip
    assert [_record_without_wall(r) for r in more] == [_record_without_wall(r) for r in one]
    assert sorted(streamed) == list(range(n))
    assert all(streamed[k]["success"] == more[k]["success"] for k in streamed)
    assert len({sum(r["ticks"].values()) for r in one}) > 1  # they end at different ticks


def test_continuous_batching_with_grasp_sites():
    # Two flat boxes get sites, the ball (8 cm tall) does not: a row without sites next to
    # rows with them gets exact zeros, so every record is the one it has alone, to the bit.
    flat = {"size": [0.12, 0.07, 0.03]}
    eps = [
        EpisodeSpec("box", (0.55, 0.02), 0.3, "camera+touch", 7, flat).to_dict(),
        EpisodeSpec("ball", (0.55, 0.05), 0.0, "camera+touch", 3).to_dict(),
        EpisodeSpec("box", (0.5, -0.08), -0.5, "camera+touch", 8, flat).to_dict(),
    ]
    config = {"hold_time": 0.2, "lift_time": 0.3, "lift_height": 0.02, "max_reach_ticks": 30,
              "gp_max_points": 30, "attempts": 1, "grasp_site": True}  # fmt: skip
    one = run_episode_records(eps, config=config, slots=1)
    more = run_episode_records(eps, config=config, slots=2)
    assert [_record_without_wall(r) for r in more] == [_record_without_wall(r) for r in one]


_LIFT_ROWS = """
import torch
from torch_gpis.sim.episode import EpisodeConfig, GraspEpisodes
from torch_gpis.sim.scene import ObjectSpec
torch.set_num_threads(1)
ep = GraspEpisodes([ObjectSpec("box")], EpisodeConfig(shape_source="camera+touch"))
home = ep.robot.home(like=torch.zeros(14, dtype=torch.float64))
differ, lifted = 0, 0.0
for k, seed in ((6, 0), (7, 1), (7, 2)):
    gen = torch.Generator().manual_seed(seed)
    q = home + 0.3 * torch.randn(k, 14, dtype=torch.float64, generator=gen)
    start = torch.stack([ep._hand_points(q[i]) for i in range(k)])
    shift = torch.zeros(k, 3, dtype=torch.float64)
    shift[:, 2] = 0.004 * torch.rand(k, dtype=torch.float64, generator=gen)
    together = ep._shift_ik(start, q, shift)
    moved = ep.robot.forward(together, jacobian=False).pos[:, ep._lift_index] - start
    lifted = max(lifted, float((moved[..., 2] - shift[:, None, 2]).abs().max()))
    for i in range(k):
        alone = ep._shift_ik(start[i : i + 1], q[i : i + 1], shift[i : i + 1])
        differ += not torch.equal(alone, together[i : i + 1])
print(differ, lifted)
"""


def test_the_lift_ik_gives_every_row_what_it_gives_alone_to_the_bit():
    # MKL picks its kernels by the operands' alignment, so a batched matmul's result for a
    # row depended on the row's place in the batch: the lift's IK differed in the last bit
    # for odd rows, and the physics turned that into another outcome (a development object
    # lifted alone and not in slot 2 of 4). Run without this test process's MKL_CBWR, as
    # `evaluate` runs.
    a = torch.randn(5, 9, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    b = torch.randn(5, 9, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(_rows_gram(a), a @ a.mT, rtol=1e-13, atol=1e-13)
    assert torch.allclose(_rows_mT(a, b), a.mT @ b, rtol=1e-13, atol=1e-13)
    env = {k: v for k, v in os.environ.items() if k != "MKL_CBWR"}
    out = subprocess.run([sys.executable, "-c", _LIFT_ROWS], env=env, check=True,
                         capture_output=True, text=True).stdout.split()  # fmt: skip
    differ, lifted = int(out[-2]), float(out[-1])
    assert lifted < 1e-4  # the IK lifts the hand points by the shift
    assert differ == 0
