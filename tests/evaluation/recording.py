"""Batch function for round-trip tests: the grasp episodes, plus a copy of what they recorded.

:func:`run_batch` runs :func:`torch_gpis.sim.batch.run_episode_records` and pickles each
episode's returned outcome and arrays to ``reference/<episode id>.pkl`` in the worker, before
the runner sees them: what the stored files must give back.
"""

from __future__ import annotations

import pickle
from pathlib import Path

from torch_gpis.sim.batch import ARRAYS_KEY, run_episode_records


def run_batch(episodes: list[dict], record_data: bool = False, reference: str = "", **kw):
    """The grasp batch function; with ``reference`` each result is also pickled there."""
    out = run_episode_records(episodes, record_data=record_data, **kw)
    if reference:
        Path(reference).mkdir(parents=True, exist_ok=True)
        for ep, res in zip(episodes, out, strict=True):
            ref = {"outcome": {k: v for k, v in res.items() if k != ARRAYS_KEY},
                   "arrays": res.get(ARRAYS_KEY)}  # fmt: skip
            (Path(reference) / f"{ep['episode_id']}.pkl").write_bytes(pickle.dumps(ref))
    return out
