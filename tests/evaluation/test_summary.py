import pytest
import torch

from torch_gpis.evaluation import episodes_to_tensors, format_table, summarize, wilson_interval
from torch_gpis.evaluation.results import ResultsFile


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    lo, hi = wilson_interval(10, 10)
    assert hi == 1.0 and lo == pytest.approx(0.7225, abs=1e-4)


def records():
    out = []
    for i in range(12):
        out.append(
            {
                "episode_id": f"e{i}",
                "object": ["box", "ball"][i % 2],
                "shape_source": ["gp", "par"][i // 6],
                "position": [0.5, 0.01 * i],
                "yaw": 0.0,
                "success": i % 3 != 0,
                "failure_reason": None if i % 3 else "slipped",
                "batch_wall_s": 2.0,
                "batch_size": 4,
            }
        )
    return out


def test_summary_counts_and_table():
    s = summarize(records())
    assert s["episodes"] == 12 and s["successes"] == 8
    assert s["success_rate"] == pytest.approx(8 / 12)
    assert s["per_object"]["box"]["episodes"] == 6
    assert s["per_shape_source"]["gp"]["successes"] == sum(i % 3 != 0 for i in range(6))
    assert s["failure_reasons"] == {"slipped": 4}
    assert s["seconds_per_episode"] == pytest.approx(0.5)
    table = format_table(s)
    assert "box" in table and "all" in table


def test_results_file_drops_torn_line_and_duplicates(tmp_path):
    f = ResultsFile(tmp_path / "episodes.jsonl")
    f.append(records()[:3])
    f.append(records()[2:4])  # e2 twice
    with open(f.path, "ab") as fh:
        fh.write(b'{"episode_id": "e9", "succ')  # killed mid-write
    loaded = f.load()
    assert list(loaded) == ["e0", "e1", "e2", "e3"]
    assert f.path.read_bytes().endswith(b"\n")  # repaired: the next append starts a clean line


def test_episodes_to_tensors():
    recs = records()
    recs[1]["pressure"] = None
    recs[0]["pressure"] = [1.0, 2.0]
    t = episodes_to_tensors(recs, fields=("position", "success", "pressure"))
    assert t["position"].shape == (12, 2)
    torch.testing.assert_close(t["success"][:3], torch.tensor([0.0, 1.0, 1.0]))
    assert t["pressure"].shape == (12, 2) and torch.isnan(t["pressure"][1]).all()


def test_plot_all_successes(tmp_path):
    # 18 successes in 3 groups of 6: the Wilson upper bound rounds to just below 1.0 at n = 6,
    # which once gave a negative error bar and crashed the plot
    from torch_gpis.evaluation.summary import plot

    assert wilson_interval(6, 6)[1] < 1.0
    recs = [
        dict(r, object=["box", "cylinder", "ball"][i % 3], shape_source="parametric", success=True)
        for i, r in enumerate(records() + records()[:6])
    ]
    s = summarize(recs)
    assert s["per_object_and_source"]["box|parametric"]["episodes"] == 6
    paths = plot(recs, s, tmp_path)
    assert [p.name for p in paths] == ["success_by_object.png", "success_by_placement.png"]
    assert all(p.stat().st_size > 1000 for p in paths)
