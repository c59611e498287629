"""GraspDataset: round trip of recorded episodes, padded batches with DataLoader workers, splits."""

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from tests.evaluation.synthetic import arrays
from tests.evaluation.test_runner import FN
from torch_gpis.errors import InputDataError
from torch_gpis.evaluation import (
    GraspDataset,
    collate_episodes,
    flatten_lifts,
    make_specs,
    run_evaluation,
    split_by_object,
)
from torch_gpis.evaluation.episode_data import load_episode_data

REGION = ((0.4, 0.7), (-0.25, 0.25))


def equal(a: torch.Tensor, b) -> bool:
    b = torch.as_tensor(np.asarray(b))
    return (
        a.dtype == b.dtype
        and a.shape == b.shape
        and torch.equal(a.nan_to_num(-7), b.nan_to_num(-7))
    )


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """Two synthetic runs: 4 objects x 3 placements x 2 sources, and 2 more objects."""
    root = tmp_path_factory.mktemp("synthetic")
    a = make_specs(["box", "cylinder", "ball", "mug"], 3, ["parametric", "gp"], 1, REGION)
    b = make_specs(["can", "cup"], 2, ["gp"], 1, REGION, base_seed=5)
    run_evaluation(a, FN, root / "a", batch_size=5, progress=False, record_data=True)
    run_evaluation(b, FN, root / "b", batch_size=5, progress=False, record_data=True)
    return root, a + b


def test_items_hold_every_stored_field_of_every_folder(synthetic):
    root, sp = synthetic
    ds = GraspDataset([root / "a", root / "b"])
    assert len(ds) == len(sp) == 28
    by_id = {s.episode_id: s for s in sp}
    for i in range(len(ds)):
        item = ds[i]
        s = by_id[item["episode_id"]]
        assert item["object"] == s.object and item["shape_source"] == s.shape_source
        assert equal(item["position"], np.float32(s.position))
        for k, v in arrays(s.to_dict()).items():
            assert equal(item[k], v), k
        assert torch.isnan(item["epsilon"])  # the synthetic records have none: NaN, never 0


def test_collate_pads_sets_and_masks_them_through_two_workers(synthetic):
    root, _ = synthetic
    ds = GraspDataset([root / "a", root / "b"])
    loader = DataLoader(ds, batch_size=6, collate_fn=collate_episodes, num_workers=2)
    seen = []
    for batch in loader:
        n = len(batch["episode_id"])
        seen += batch["episode_id"]
        assert batch["q_close"].shape == (n, 14) and batch["success"].dtype == torch.bool
        for set_key, mask_key in (("cam_points", "cam_mask"), ("touch_points", "touch_mask")):
            mask = batch[mask_key]
            assert mask.shape == batch[set_key].shape[:2]
            for b, eid in enumerate(batch["episode_id"]):
                want = arrays({"episode_id": eid})[set_key]
                assert int(mask[b].sum()) == want.shape[0] and bool(mask[b, : want.shape[0]].all())
                assert torch.equal(batch[set_key][b, mask[b]], torch.from_numpy(want))
                assert (batch[set_key][b, ~mask[b]] == 0).all()  # padding
        assert batch["cam_normal_noise"].shape[2:] == (3, 3)
        assert batch["cam_normal_mask"].dtype == torch.bool
    assert sorted(seen) == sorted(r["episode_id"] for r in ds.records)


def test_collate_pads_a_later_looks_rows_as_a_set_of_their_own():
    """A replacing look's camera rows and prior points are sets; its tick and centre are not."""

    def item(n):
        return {"relook_cam_points": torch.ones(n, 3),
                "relook_cam_normal_mask": torch.ones(n, dtype=torch.bool),
                "relook_gp_prior_points": torch.ones(2 * n, 3), "relook_gp_center": torch.zeros(3),
                "relook_tick": torch.tensor(n - 1), "cam_points": torch.zeros(4, 3)}  # fmt: skip

    batch = collate_episodes([item(0), item(3)])
    assert batch["relook_cam_points"].shape == (2, 3, 3)
    assert batch["relook_cam_mask"].sum(1).tolist() == [0, 3]
    assert batch["relook_prior_mask"].sum(1).tolist() == [0, 6]
    assert batch["relook_gp_center"].shape == (2, 3) and batch["relook_tick"].tolist() == [-1, 2]
    assert batch["cam_mask"].sum(1).tolist() == [4, 4]


def test_flatten_lifts_makes_every_recorded_lift_a_row():
    """Episodes with 0, 2 and 1 lifts: three rows, in order, each pointing at its episode."""

    def item(attempts, held):
        n = len(attempts)
        return {"lifts_attempt": torch.tensor(attempts, dtype=torch.int32),
                "lifts_held": torch.tensor(held, dtype=torch.bool),
                "lifts_lift_points": torch.arange(n * 18, dtype=torch.float32).reshape(n, 6, 3),
                "lifts_epsilon": torch.full((n,), 0.1 * n),
                "gp_center": torch.zeros(3)}  # fmt: skip

    batch = collate_episodes([item([], []), item([1, 2], [False, True]), item([3], [False])])
    assert batch["lifts_mask"].tolist() == [[False, False], [True, True], [True, False]]
    rows = flatten_lifts(batch)
    assert rows["episode"].tolist() == [1, 1, 2]
    assert rows["attempt"].tolist() == [1, 2, 3]
    assert rows["held"].tolist() == [False, True, False]
    assert rows["lift_points"].shape == (3, 6, 3)
    torch.testing.assert_close(rows["lift_points"][2], torch.arange(18.0).reshape(6, 3))
    torch.testing.assert_close(rows["epsilon"], torch.tensor([0.2, 0.2, 0.1]))
    assert "gp_center" not in rows and "mask" not in rows
    with pytest.raises(InputDataError, match="lifts_mask"):
        flatten_lifts(collate_episodes([{"gp_center": torch.zeros(3)}]))


def test_split_by_object_never_shares_an_object(synthetic):
    root, _ = synthetic
    ds = GraspDataset([root / "a", root / "b"])
    parts = split_by_object(ds, (0.5, 0.25, 0.25), seed=3)
    objs = [{ds.objects[i] for i in p.indices} for p in parts]
    assert all(objs) and not (objs[0] & objs[1] or objs[0] & objs[2] or objs[1] & objs[2])
    assert sorted(i for p in parts for i in p.indices) == list(range(len(ds)))
    assert sorted(len(o) for o in objs) == [1, 2, 3]  # 6 objects by (0.5, 0.25, 0.25)
    again = split_by_object(ds, (0.5, 0.25, 0.25), seed=3)
    assert [p.indices for p in again] == [p.indices for p in parts]
    with pytest.raises(InputDataError, match="fractions"):
        split_by_object(ds, (0.7, 0.7))
    with pytest.raises(InputDataError, match="fractions"):
        split_by_object(ds, (0.1,) * 10)  # 10 parts, 6 objects


def test_folder_without_data(tmp_path):
    sp = make_specs(["box"], 2, ["gp"], 1, REGION)
    recs = run_evaluation(sp, FN, tmp_path, batch_size=2, progress=False)
    assert all("data_file" not in r for r in recs) and not (tmp_path / "data").exists()
    with pytest.raises(KeyError, match="no recorded data"):
        load_episode_data(tmp_path, recs[0])
    assert len(GraspDataset(tmp_path)) == 0
    with pytest.raises(InputDataError, match="record-data"):
        GraspDataset(tmp_path, skip_missing=False)
    with pytest.raises(FileNotFoundError):
        GraspDataset(tmp_path / "nothing")


def test_split_of_a_subset_takes_its_objects(synthetic):
    root, _ = synthetic
    ds = GraspDataset(root / "a")
    keep = [i for i in range(len(ds)) if ds.records[i]["shape_source"] == "gp"]
    sub = torch.utils.data.Subset(ds, keep)
    objs = [ds.objects[i] for i in keep]
    a, b = split_by_object(sub, (0.5, 0.5), objects=objs)
    assert {objs[i] for i in a.indices}.isdisjoint({objs[i] for i in b.indices})
    assert sorted(a.indices + b.indices) == list(range(len(keep)))
    with pytest.raises(InputDataError, match="objects"):
        split_by_object(sub, (0.5, 0.5), objects=objs[1:])


def test_round_trip_of_a_thousand_episodes(tmp_path):
    # 1 008 synthetic episodes (84 objects x 6 placements x 2 sources), 2 workers
    objects = [f"obj{k:02d}" for k in range(84)]
    sp = make_specs(objects, 6, ["parametric", "gp"], 1, REGION)
    run_evaluation(sp, FN, tmp_path, batch_size=48, workers=2, progress=False, record_data=True)
    ds = GraspDataset(tmp_path)
    assert len(ds) == len(sp) == 1008
    ids = set()
    for batch in DataLoader(ds, batch_size=100, collate_fn=collate_episodes, num_workers=2):
        for b, eid in enumerate(batch["episode_id"]):
            ids.add(eid)
            for k, v in arrays({"episode_id": eid}).items():
                got = batch[k][b]
                mask = {"cam": batch["cam_mask"], "touch": batch["touch_mask"]}.get(k.split("_")[0])
                if mask is not None:
                    got = got[mask[b]]
                assert equal(got, v), k
    assert ids == {s.episode_id for s in sp}
