import pytest

pytest.importorskip("pybullet")

from torch_gpis.errors import InputDataError  # noqa: E402
from torch_gpis.evaluation import EpisodeSpec  # noqa: E402
from torch_gpis.sim.batch import run_episode_records  # noqa: E402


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
