"""A small real ``--record-data`` run: what the episodes recorded, stored and read back.

Two short camera+touch episodes (a ball and a box, both grasped and lifted) run through the
runner; the batch function keeps a copy of what each episode returned
(tests/evaluation/recording.py). The dataset must give back every field unchanged, and the
recorded arrays must be what the episode used: the GP rebuilt from them predicts what the
episode's own GP predicted at the contacts, and the stored contacts give the recorded epsilon.
"""

import pickle

import numpy as np
import pytest
import torch

pytest.importorskip("pybullet")

from torch_gpis.control.robot import Robot  # noqa: E402
from torch_gpis.evaluation import EpisodeSpec, GraspDataset, run_evaluation  # noqa: E402
from torch_gpis.evaluation.episode_gp import episode_posterior  # noqa: E402
from torch_gpis.evaluation.grasp_dataset import RECORD_FIELDS  # noqa: E402
from torch_gpis.geometry.grasp_quality import epsilon_quality  # noqa: E402
from torch_gpis.sim.episode import CLOSURE_TOL, EpisodeConfig  # noqa: E402

SHORT = {"lift_time": 0.5, "hold_time": 0.3, "gp_max_points": 80}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("recorded")
    specs = [
        EpisodeSpec("ball", (0.55, 0.0), 0.0, "camera+touch", 1),
        EpisodeSpec("box", (0.5, 0.08), 0.3, "camera+touch", 2),
    ]
    options = {"config": SHORT, "reference": str(root / "reference")}
    run_evaluation(specs, "tests.evaluation.recording:run_batch", root / "out", batch_size=2,
                   progress=False, record_data=True, batch_options=options)  # fmt: skip
    ds = GraspDataset(root / "out")
    refs = {
        s.episode_id: pickle.loads((root / "reference" / f"{s.episode_id}.pkl").read_bytes())
        for s in specs
    }
    return ds, refs


def test_dataset_gives_back_every_recorded_field(run):
    ds, refs = run
    assert len(ds) == 2
    for item in ds:
        ref = refs[item["episode_id"]]
        assert item["success"].item() == ref["outcome"]["success"]
        for k in RECORD_FIELDS:
            if k in ("position", "yaw"):
                continue  # the spec's fields, not the episode's
            want = ref["outcome"][k]
            want = torch.tensor(np.nan if want is None else want, dtype=torch.float32)
            torch.testing.assert_close(item[k], want, equal_nan=True)
        assert set(ref["arrays"]) <= set(item)
        for k, want in ref["arrays"].items():
            got, want = item[k], np.array(want)
            assert got.dtype == torch.from_numpy(want).dtype and got.shape == want.shape, k
            assert torch.equal(got.nan_to_num(-7), torch.from_numpy(want).nan_to_num(-7)), k


def test_recorded_arrays_are_what_the_episode_used(run):
    ds, refs = run
    q = Robot().home().numel()
    cfg = EpisodeConfig()
    with_contacts = 0
    for item in ds:
        out = refs[item["episode_id"]]["outcome"]
        assert item["grasped"] and out["epsilon"] is not None  # both episodes lifted
        # every touch the GP got, with a pad index and a tick inside the reach/guard/close
        k = item["touch_points"].shape[0]
        assert k == out["touch_observations"] > 0
        assert ((item["touch_pad"] >= 0) & (item["touch_pad"] < 6)).all()
        # (a regrasp's earlier attempts also lifted or retreated; the last one's lift and
        # hold end the episode, and nothing is touched in them)
        last = out["grasp_attempts"][-1]["ticks"]
        pre_lift = sum(out["ticks"].values()) - last["lift"] - last["hold"]
        assert (item["touch_tick"] >= 1).all() and (item["touch_tick"] < pre_lift).all()
        if len(out["grasp_attempts"]) == 1:
            assert pre_lift == sum(out["ticks"][p] for p in ("reach", "guard", "close"))
        assert (item["touch_tick"].diff() >= 0).all()
        assert torch.allclose(item["touch_normals"].norm(dim=-1), torch.ones(k), atol=1e-5)
        assert item["q_close"].shape == item["q_hold"].shape == (q,)
        assert torch.isfinite(item["q_close"]).all() and torch.isfinite(item["q_hold"]).all()
        # the lift-off contacts give the recorded sensed epsilon (float32 storage)
        m = item["lift_mask"]
        inward = torch.where(m[:, None], -item["lift_normals"], 0.0).double()
        pts = item["lift_points"].double()[None]
        eps = epsilon_quality(pts, inward[None], cfg.grasp_friction, edges=cfg.quality_edges,
                              mask=m[None])  # fmt: skip
        eps = float(eps) if float(eps) > CLOSURE_TOL else 0.0
        assert eps == pytest.approx(out["epsilon"], rel=1e-4, abs=1e-6)
        assert (item["lift_pressure"][m] > 0).all() and (item["lift_force"][~m] == 0).all()
        if not m.any():  # lifted after a closing that pressed nothing: no contacts to check
            continue
        with_contacts += 1
        # the GP rebuilt from the camera observations, touches and free space predicts at the
        # contacts what the episode's GP did
        post = episode_posterior(item)
        x = item["lift_points"].double()[None]
        f, g = post.mean_and_grad(x)
        var = post.variance(x)
        torch.testing.assert_close(f[0, m], item["lift_f"][m].double(), atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(g[0, m], item["lift_grad"][m].double(), atol=1e-3, rtol=1e-4)
        torch.testing.assert_close(var[0, m], item["lift_var"][m].double(), atol=1e-6, rtol=1e-3)
        assert torch.isnan(item["lift_f"][~m]).all()
        # without the touches the same GP predicts differently there: they are in the data
        bare = episode_posterior({**item, "touch_points": item["touch_points"][:0]})
        assert (bare.mean(x)[0, m] - item["lift_f"][m].double()).abs().max() > 1e-3
    assert with_contacts >= 1
