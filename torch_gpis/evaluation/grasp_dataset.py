"""Recorded grasp episodes as a ``torch.utils.data.Dataset``, padded batches, splits by object.

An item is one episode of an evaluation run with ``--record-data``: its outcome fields from
``episodes.jsonl`` and its arrays from the batch's sidecar
(:mod:`torch_gpis.evaluation.episode_data`); the fields and their shapes are listed in
docs/evaluation.md#episode-data. :func:`collate_episodes` pads the variable-length sets (camera
observations, touches, free-space points, prior points, and a later look's camera rows and
prior points) to the batch's longest and adds a mask
per set, so ``DataLoader(dataset, batch_size=..., collate_fn=collate_episodes,
num_workers=2)`` works. :func:`split_by_object` splits by object, never putting episodes of one
object into two parts. :func:`flatten_lifts` makes every recorded lift of a batch (each
attempt's) a row of its own.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, Subset

from torch_gpis.errors import InputDataError
from torch_gpis.evaluation.dataset import load_episodes
from torch_gpis.evaluation.episode_data import load_episode_data

#: Variable-length sets: field-name prefix -> name of the set's mask `(B, N)` in a batch.
SETS = {"cam_": "cam_mask", "touch_": "touch_mask", "free_": "free_mask", "gp_prior_": "prior_mask",
        "relook_cam_": "relook_cam_mask", "relook_gp_prior_": "relook_prior_mask",
        "lifts_": "lifts_mask"}  # fmt: skip
#: Outcome fields of the record in an item: float32 scalars or vectors, NaN where None.
RECORD_FIELDS = (
    "epsilon",
    "epsilon_true",
    "force_closure",
    "lift",
    "slip",
    "position",
    "yaw",
    "touch_observations",
    "closing_timed_out",
    "contact_count",
    "final_pressure",
    "finger_pressure",
)
#: String fields of an item (lists in a batch).
STRING_FIELDS = ("episode_id", "object", "shape_source", "folder")


def _set_of(name: str) -> str | None:
    if name in RECORD_FIELDS:  # e.g. touch_observations: a count, not a set
        return None
    return next((p for p in SETS if name.startswith(p)), None)


class GraspDataset(Dataset):
    """The recorded episodes of one or more evaluation folders.

    Args:
        folders: Output folders of ``torch-gpis evaluate --record-data`` (or one folder).
        skip_missing: Skip episodes without recorded arrays (a failed batch, a run without
            ``--record-data``); with False they are an error.

    Attributes:
        records: The JSON records, in item order (folders in order, each in file order).

    Items are dicts: the :data:`STRING_FIELDS` as strings, ``success`` `()` bool, the
    :data:`RECORD_FIELDS` as float32 tensors, and every recorded array as a tensor of its
    stored dtype (docs/evaluation.md#episode-data).
    """

    def __init__(
        self, folders: str | os.PathLike | list[str | os.PathLike], skip_missing: bool = True
    ) -> None:
        if isinstance(folders, (str, os.PathLike)):
            folders = [folders]
        if not folders:
            raise InputDataError("`folders` is empty")
        self.records: list[dict] = []
        self._folders: list[Path] = []
        seen: set[str] = set()
        for f in folders:
            folder = Path(f)
            recs = load_episodes(folder)
            missing = [r["episode_id"] for r in recs if not r.get("data_file")]
            if missing and not skip_missing:
                raise InputDataError(
                    f"`folders`: {len(missing)} episodes of {folder} have no recorded data "
                    "(run it with --record-data, or pass skip_missing=True)"
                )
            for r in recs:
                if r.get("data_file") and r["episode_id"] not in seen:
                    seen.add(r["episode_id"])
                    self.records.append(r)
                    self._folders.append(folder)

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> dict:
        r, folder = self.records[index], self._folders[index]
        item: dict = {k: str(r.get(k, "")) for k in STRING_FIELDS if k != "folder"}
        item["folder"] = str(folder)
        item["success"] = torch.tensor(bool(r["success"]))
        for k in RECORD_FIELDS:
            v = r.get(k)
            item[k] = torch.as_tensor(
                np.nan if v is None else np.asarray(v, dtype=np.float64), dtype=torch.float32
            )
        for k, v in load_episode_data(folder, r).items():
            if k in item:
                raise InputDataError(f"recorded field {k!r} clashes with a record field")
            item[k] = torch.from_numpy(np.array(v))  # (ascontiguousarray makes 0-d 1-d)
        return item

    @property
    def objects(self) -> list[str]:
        """The object of every item."""
        return [r["object"] for r in self.records]


def collate_episodes(items: list[dict]) -> dict:
    """A batch of items: strings as lists, sets padded to `(B, N_max, ...)` with masks.

    Fixed-shape fields are stacked to `(B, ...)`; a set's fields (prefixes in :data:`SETS`)
    are padded with zeros (False for bool) along their first dimension, and the set's mask
    `(B, N_max)` is True on real rows.
    """
    if not items:
        raise InputDataError("`items` is empty")
    out: dict = {}
    lengths: dict[str, list[int]] = {}
    for k in items[0]:
        vals = [it[k] for it in items]
        if k in STRING_FIELDS:
            out[k] = vals
            continue
        prefix = _set_of(k)
        if prefix is None:
            out[k] = torch.stack(vals)
            continue
        n = [v.shape[0] for v in vals]
        if lengths.setdefault(prefix, n) != n:
            raise InputDataError(f"field {k!r} disagrees in length with its set {prefix!r}")
        pad = torch.zeros(len(vals), max(n, default=0), *vals[0].shape[1:], dtype=vals[0].dtype)
        for b, v in enumerate(vals):
            pad[b, : v.shape[0]] = v
        out[k] = pad
    for prefix, n in lengths.items():
        t = torch.tensor(n)
        out[SETS[prefix]] = torch.arange(int(t.max()) if len(n) else 0)[None] < t[:, None]
    return out


def flatten_lifts(batch: dict) -> dict[str, torch.Tensor]:
    """Every recorded lift of a collated batch as a row of its own.

    An episode records each attempt that lifted (``lifts_*``, the inputs of
    :func:`~torch_gpis.control.grasp_scorer.grasp_features` as its pre-lift check saw them,
    ``lifts_attempt`` and ``lifts_held``). The ``L`` lifts of the batch's episodes become rows:

    Returns:
        The ``lifts_`` fields without the prefix, `(L, ...)` each (so ``grasp_features``
        takes the dict as it is; ``held`` `(L,)` bool is the label, the attempt's lift held),
        and ``episode`` `(L,)` int64, the batch row of each lift's episode.

    Raises:
        InputDataError: The batch has no ``lifts_mask`` (data recorded before the lifts were).
    """
    if "lifts_mask" not in batch:
        raise InputDataError("`batch` has no recorded lifts (`lifts_mask`): record it again")
    mask = batch["lifts_mask"]
    out = {k[len("lifts_"):]: v[mask] for k, v in batch.items()
           if k.startswith("lifts_") and k != "lifts_mask"}  # fmt: skip
    out["episode"] = torch.nonzero(mask)[:, 0]
    return out


def split_by_object(
    dataset: Dataset,
    fractions: tuple[float, ...] = (0.8, 0.2),
    seed: int = 0,
    objects: list[str] | None = None,
) -> tuple[Subset, ...]:
    """Disjoint subsets by object: every episode of an object lands in the same part.

    Args:
        dataset: The episodes (a :class:`GraspDataset`, or any dataset with ``objects``).
        fractions: Share of the *objects* in each part (positive, summing to 1).
        seed: Seed of the object permutation.
        objects: The object of every item (default ``dataset.objects``), e.g. for a
            :class:`~torch.utils.data.Subset` of a :class:`GraspDataset`.

    Returns:
        One :class:`~torch.utils.data.Subset` per fraction.
    """
    if not fractions or any(f <= 0 for f in fractions) or abs(sum(fractions) - 1) > 1e-9:
        raise InputDataError(f"`fractions` must be positive and sum to 1, got {fractions}")
    per_item = list(dataset.objects if objects is None else objects)
    if len(per_item) != len(dataset):
        raise InputDataError(f"`objects` must name {len(dataset)} items, got {len(per_item)}")
    objects = sorted(set(per_item))
    if len(objects) < len(fractions):
        raise InputDataError(
            f"`fractions`: {len(fractions)} parts need as many objects, got {len(objects)}"
        )
    perm = torch.randperm(len(objects), generator=torch.Generator().manual_seed(seed)).tolist()
    n, k = len(objects), len(fractions)
    cuts = np.round(np.cumsum((0.0, *fractions)) * n).astype(int)
    for p in range(1, k):  # every part gets at least one object
        cuts[p] = min(max(cuts[p], cuts[p - 1] + 1), n - (k - p))
    part = {objects[j]: p for p in range(k) for j in perm[cuts[p] : cuts[p + 1]]}
    idx: list[list[int]] = [[] for _ in fractions]
    for i, obj in enumerate(per_item):
        idx[part[obj]].append(i)
    return tuple(Subset(dataset, ix) for ix in idx)
