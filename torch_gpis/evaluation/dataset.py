"""Evaluation results as a dataset for learning pipelines.

``episodes.jsonl`` holds one JSON record per episode: its parameters (``episode_id``,
``object``, ``position``, ``yaw``, ``shape_source``, ``seed``, ``extra``), the outcome fields
the episode function returned (at least ``success`` and ``failure_reason``; for grasping also
pressures, contact counts, slip, time to contact, ...), and bookkeeping (``attempts``,
``batch_size``, ``batch_wall_s``, ``worker``).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from torch_gpis.evaluation.results import ResultsFile


def load_episodes(path: str | os.PathLike) -> list[dict]:
    """All records of a results file (or of ``<folder>/episodes.jsonl``), one per episode."""
    p = Path(path)
    if p.is_dir():
        p = p / "episodes.jsonl"
    if not p.exists():
        raise FileNotFoundError(f"no results file at {p}")
    return list(ResultsFile(p).load(repair=False).values())


def episodes_to_tensors(
    records: list[dict],
    fields: tuple[str, ...] = ("position", "yaw", "success"),
    dtype=torch.float32,
) -> dict[str, torch.Tensor]:
    """Stack numeric fields of the records into tensors `(E, ...)` (E episodes).

    Bools become 0/1; lists become trailing dimensions (all records must agree in shape).
    Records lacking a field (e.g. failed before contact) give NaN there, never a silent 0.
    """
    out = {}
    for name in fields:
        rows = []
        shape = None
        for r in records:
            v = r.get(name)
            if v is not None:
                t = torch.as_tensor(v, dtype=dtype)
                shape = t.shape
        for r in records:
            v = r.get(name)
            rows.append(
                torch.full(shape or (), float("nan"), dtype=dtype)
                if v is None
                else torch.as_tensor(v, dtype=dtype)
            )
        out[name] = torch.stack(rows) if rows else torch.empty(0, dtype=dtype)
    return out
