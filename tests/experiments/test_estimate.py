"""``torch-gpis estimate`` end to end at a small size."""

import json

import pytest

from torch_gpis.cli import main


def _summary(out):
    data = json.loads((out / "summary.json").read_text())
    for name in ("fig5.png", "fig6.png", "compare.png"):
        assert (out / name).stat().st_size > 1000
    return data["variants"]


def test_gp_experiment_median_rises_with_observations(tmp_path):
    out = tmp_path / "gp"
    argv = ["estimate", "--dim", "2", "--objects", "12", "--max-observations", "8",
            "--resolution", "48", "--features", "128", "--stereo-points", "10",
            "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    v = _summary(out)
    assert set(v) == {"stereo", "touch", "points", "fused"}
    touch = v["touch"]
    assert touch["count"] == list(range(1, 9))
    for q05, med, q95 in zip(touch["q05"], touch["median"], touch["q95"], strict=True):
        assert q05 <= med <= q95 <= 1.0
    # more touches, better estimates; normals help; the camera's view helps the touches
    assert touch["median"][-1] > touch["median"][0] + 0.3
    assert touch["median"][-1] > 0.6
    assert touch["median"][-1] > v["points"]["median"][-1]
    assert v["fused"]["median"][0] > touch["median"][0]


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_mesh_experiment_runs_on_the_duck(tmp_path):
    out = tmp_path / "duck"
    argv = ["estimate", "--source", "mesh", "--mesh", "duck", "--objects", "2",
            "--max-observations", "20", "--resolution", "20", "--fit-steps", "20",
            "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    v = _summary(out)
    touch = v["touch"]
    assert touch["count"] == [5, 10, 20]
    assert touch["median"][-1] > 0.6
    assert touch["median"][-1] > touch["median"][0]
