"""The grasp scorer's features (values worked out by hand), checkpoints and their errors."""

import math

import pytest
import torch

from torch_gpis.control.grasp_scorer import (
    FEATURE_INPUTS,
    GraspScorer,
    grasp_features,
    load_grasp_scorer,
)
from torch_gpis.errors import InputDataError


def grasp(batch: int = 2, dtype=torch.float32) -> dict:
    """Two grasps: pads 0 and 3 in contact (the second grasp: pad 0 only)."""
    mask = torch.zeros(batch, 6, dtype=torch.bool)
    mask[:, 0] = True
    mask[0, 3] = True
    pts = torch.zeros(batch, 6, 3, dtype=dtype)
    pts[:, 0] = torch.tensor([0.6, 0.0, 0.05], dtype=dtype)
    pts[0, 3] = torch.tensor([0.5, 0.0, 0.09], dtype=dtype)
    nrm = torch.zeros(batch, 6, 3, dtype=dtype)
    nrm[..., 0] = 1.0
    nan = torch.full((batch, 6), math.nan, dtype=dtype)
    f = torch.where(mask, torch.tensor(0.004, dtype=dtype), nan)
    grad = torch.where(mask[..., None], torch.tensor([30.0, 40.0, 0.0], dtype=dtype), math.nan)
    var = torch.where(mask, torch.tensor(0.25, dtype=dtype), nan)
    return {
        "lift_mask": mask, "lift_points": pts, "lift_normals": nrm,
        "lift_force": torch.where(mask, 2.0, 0.0).to(dtype),
        "lift_pressure": torch.where(mask, 3000.0, 0.0).to(dtype),
        "lift_f": f, "lift_grad": grad, "lift_var": var,
        "gp_hyper": torch.tensor([[0.05, 1.0, 50.0]] * batch, dtype=dtype),
        "gp_center": torch.tensor([[0.55, 0.0, 0.05]] * batch, dtype=dtype),
        "gp_radius": torch.full((batch,), 0.1, dtype=dtype),
        "epsilon": torch.tensor([0.02, 0.0], dtype=dtype)[:batch],
        "touch_observations": torch.tensor([7.0, 3.0], dtype=dtype)[:batch],
    }  # fmt: skip


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_features_by_hand(dtype):
    x, names = grasp_features(grasp(dtype=dtype))
    assert x.dtype == torch.float32 and x.shape == (2, len(names)) == (2, 68)
    col = {n: x[:, k] for k, n in enumerate(names)}
    # pad 0 of both grasps
    assert col["contact[0]"].tolist() == [1.0, 1.0]
    torch.testing.assert_close(col["log_pressure[0]"], torch.full((2,), math.log(4.0)))
    torch.testing.assert_close(col["distance[0]"], torch.full((2,), 0.004 / 50))  # f / c
    torch.testing.assert_close(col["slope_ratio[0]"], torch.full((2,), 1.0))  # |(30, 40)| / 50
    torch.testing.assert_close(col["grad_normal_cos[0]"], torch.full((2,), 0.6))  # 30 / 50
    torch.testing.assert_close(col["rel_std[0]"], torch.full((2,), 0.5))  # sqrt(0.25) / 1
    torch.testing.assert_close(col["rel_x[0]"], torch.full((2,), 0.5))  # (0.6 - 0.55) / 0.1
    # pad 3: a contact in the first grasp only; nothing (not NaN) in the second
    torch.testing.assert_close(col["rel_z[3]"], torch.tensor([0.4, 0.0]))
    assert col["contact[3]"].tolist() == [1.0, 0.0] and torch.isfinite(x).all()
    for k in range(6):  # pads without contact: every feature zero
        if k not in (0, 3):
            assert all(float(col[f"{n}[{k}]"].abs().max()) == 0 for n in ("distance", "rel_x"))
    assert col["contacts"].tolist() == [2.0, 1.0]
    assert col["fingers"].tolist() == [2.0, 1.0]  # pads 0 and 3: fingers 0 and 1
    torch.testing.assert_close(col["centroid_z"], torch.tensor([0.2, 0.0]))
    torch.testing.assert_close(col["epsilon"], torch.tensor([0.02, 0.0]))
    assert col["touches"].tolist() == [7.0, 3.0]
    torch.testing.assert_close(col["log_length_scale"], torch.full((2,), math.log(0.05)))
    torch.testing.assert_close(col["log_radius"], torch.full((2,), math.log(0.1)))


def test_bad_inputs_name_the_field():
    g = grasp()
    with pytest.raises(InputDataError, match="lift_var"):
        grasp_features({k: v for k, v in g.items() if k != "lift_var"})
    with pytest.raises(InputDataError, match="gp_center"):
        grasp_features({**g, "gp_center": g["gp_center"][:, :2]})
    with pytest.raises(InputDataError, match="epsilon"):
        grasp_features({**g, "epsilon": g["epsilon"][:1]})  # another batch size
    assert set(FEATURE_INPUTS) == set(g)


def test_checkpoint_round_trip_and_errors(tmp_path):
    names = grasp_features(grasp())[1]
    torch.manual_seed(0)
    model = GraspScorer(names, hidden=8, mean=torch.randn(68), std=torch.rand(68) + 0.5,
                        threshold=0.3)  # fmt: skip
    path = tmp_path / "s.pt"
    model.eval().save(path, auc={"cv_scorer": 0.9})
    back = load_grasp_scorer(path)
    assert back.threshold == 0.3 and back.names == names and not back.training
    p = back.score(grasp())
    assert p.shape == (2,) and ((p > 0) & (p < 1)).all()
    torch.testing.assert_close(p, model.score(grasp()))
    assert load_grasp_scorer(path) is back  # loaded once per process and file version
    with pytest.raises(InputDataError, match="no checkpoint"):
        load_grasp_scorer(tmp_path / "none.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputDataError, match="not a checkpoint"):
        load_grasp_scorer(tmp_path / "junk.pt")
    torch.save({"format": 1, "state_dict": {}, "features": names[:-1], "hidden": 8,
                "threshold": 0.5}, tmp_path / "old.pt")  # fmt: skip
    with pytest.raises(InputDataError, match="other features"):
        load_grasp_scorer(tmp_path / "old.pt")


def test_ignored_features_change_nothing_and_survive_the_checkpoint(tmp_path):
    names = grasp_features(grasp())[1]
    torch.manual_seed(1)
    model = GraspScorer(names, hidden=8, ignore=["touches", "distance"]).eval()
    assert model.keep.sum() == 68 - 1 - 6
    g = grasp()
    moved = {**g, "touch_observations": g["touch_observations"] + 40,
             "lift_f": g["lift_f"] + 0.01}  # fmt: skip
    torch.testing.assert_close(model.score(moved), model.score(g))  # ignored: no effect
    other = {**g, "lift_force": g["lift_force"] + 5.0}
    assert not torch.allclose(model.score(other), model.score(g))  # a kept feature matters
    model.save(tmp_path / "i.pt")
    back = load_grasp_scorer(tmp_path / "i.pt")
    assert back.ignore == ["touches", "distance"]
    torch.testing.assert_close(back.score(moved), model.score(g))
    assert "keep" not in back.state_dict()  # old checkpoints (no `ignore`) still load
    with pytest.raises(InputDataError, match="ignore"):
        GraspScorer(names, ignore=["tuches"])
