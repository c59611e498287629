"""The learned scorer as the episodes' pre-lift check, on real camera+touch episodes.

Two balls, each with a scorer checkpoint that reaches the worker process by path (the
episode's ``extra``): one that rejects every grasp (threshold above 1), with two attempts (the
first closing is reopened and regrasped, the second lifts anyway: no attempt left), the same
with one attempt and one rejection that uses none (the same two closings), and one
that accepts every grasp (threshold 0). The features each episode computed live at its last
pre-lift check must equal those computed from its stored sidecar by the same function (what
training sees), and so must the score.
"""

import pickle

import pytest
import torch

pytest.importorskip("pybullet")

from torch_gpis.control.grasp_scorer import (  # noqa: E402
    GraspScorer,
    feature_names,
    grasp_features,
    load_grasp_scorer,
)
from torch_gpis.evaluation import (  # noqa: E402
    EpisodeSpec,
    GraspDataset,
    collate_episodes,
    flatten_lifts,
    run_evaluation,
)

SHORT = {"lift_time": 0.5, "hold_time": 0.3, "gp_max_points": 80}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("scored")
    torch.manual_seed(0)
    model = GraspScorer(feature_names(), hidden=8).eval()
    for name, threshold in (("reject", 1.5), ("accept", 0.0)):
        model.threshold = threshold
        model.save(root / f"{name}.pt")
    specs = [
        EpisodeSpec("ball", (0.55, 0.0), 0.0, "camera+touch", 1,
                    extra={"scorer": str(root / "reject.pt"), "attempts": 2}),
        EpisodeSpec("ball", (0.55, 0.0), 0.0, "camera+touch", 1,
                    extra={"scorer": str(root / "reject.pt"), "attempts": 1,
                           "scorer_rejections": 1}),
        EpisodeSpec("ball", (0.55, 0.0), 0.0, "camera+touch", 1,
                    extra={"scorer": str(root / "accept.pt")}),
    ]  # fmt: skip
    options = {"config": SHORT, "reference": str(root / "ref"), "capture_features": True}
    recs = run_evaluation(specs, "tests.evaluation.recording:run_batch", root / "out",
                          batch_size=1, progress=False, record_data=True,
                          batch_options=options)  # fmt: skip
    ds = GraspDataset(root / "out")
    by_id = {r["episode_id"]: r for r in recs}
    out = {}
    for name, s in zip(("reject", "free", "accept"), specs, strict=True):
        ref = pickle.loads((root / "ref" / f"{s.episode_id}.pkl").read_bytes())
        item = next(it for it in ds if it["episode_id"] == s.episode_id)
        out[name] = (by_id[s.episode_id], ref["live_features"], item, root / f"{name}.pt")
    return out


def test_a_rejected_grasp_is_reopened_and_regrasped(run):
    rec, live, _, _ = run["reject"]
    first, last = rec["grasp_attempts"]
    assert first["reason"].startswith("low grasp score") and first["pressed"] > 0
    assert 0 < first["score"] < 1 and 0 < last["score"] < 1  # every closing is scored
    assert last["reason"] == rec["failure_reason"]  # the last attempt lifted: no check left
    assert len(live) == 2 and not torch.equal(live[0], live[1])  # another grasp the 2nd time
    (only,) = run["accept"][0]["grasp_attempts"]  # accepted: one attempt
    assert "low grasp score" not in str(only["reason"])


def test_a_free_rejection_regrasps_without_using_an_attempt(run):
    """One attempt and one free rejection: the closings of two attempts, the same episode."""
    rec, live, _, _ = run["free"]
    ref, ref_live, _, _ = run["reject"]
    first, last = rec["grasp_attempts"]
    assert first["reason"].startswith("low grasp score")  # free: the episode went on
    assert last["reason"] == rec["failure_reason"]  # the second was rejected too, but lifted
    assert [a["attempt"] for a in rec["grasp_attempts"]] == [1, 2]
    assert rec["success"] == ref["success"]
    for a, b in zip(live, ref_live, strict=True):  # the same grasps as with two attempts
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", ["reject", "accept"])
def test_live_features_equal_the_sidecars(run, name):
    rec, live, item, path = run[name]
    assert item["grasped"]
    batch = collate_episodes([item])
    stored, _ = grasp_features(batch)
    torch.testing.assert_close(stored, live[-1], rtol=1e-6, atol=1e-6)
    score = float(load_grasp_scorer(path).score(batch)[0])
    assert score == pytest.approx(rec["grasp_attempts"][-1]["score"], abs=1e-6)
    if name == "accept":  # a grasp with contacts: the GP features are not all zero
        assert item["lift_mask"].sum() >= 2
        col = dict(zip(feature_names(), stored[0].tolist(), strict=True))
        assert any(col[f"slope_ratio[{p}]"] > 0 for p in range(6))


def test_every_lift_is_recorded_with_its_live_features(run):
    """The rejected first closing never lifted: one recorded lift, the second attempt's."""
    for name, n_attempts in (("reject", 2), ("accept", 1)):
        rec, live, item, _ = run[name]
        lifts = flatten_lifts(collate_episodes([item]))
        assert lifts["attempt"].tolist() == [n_attempts]
        assert lifts["held"].tolist() == [bool(rec["success"])]
        torch.testing.assert_close(grasp_features(lifts)[0], live[-1], rtol=1e-6, atol=1e-6)
        assert float(lifts["epsilon"][0]) == pytest.approx(rec["grasp_attempts"][-1]["epsilon"])
