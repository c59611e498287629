"""Batch function for round-trip tests: the grasp episodes, plus a copy of what they recorded.

:func:`run_batch` runs :func:`torch_gpis.sim.batch.run_episode_records` and pickles each
episode's returned outcome and arrays to ``reference/<episode id>.pkl`` in the worker, before
the runner sees them: what the stored files must give back. With ``capture_features`` (a
batch of one episode) the reference also holds the grasp scorer's features of every pre-lift
check the episode made (``live_features``, in order).
"""

from __future__ import annotations

import pickle
from pathlib import Path

from torch_gpis.control import grasp_scorer
from torch_gpis.sim.batch import ARRAYS_KEY, run_episode_records


def run_batch(
    episodes: list[dict],
    record_data: bool = False,
    reference: str = "",
    capture_features: bool = False,
    **kw,
):
    """The grasp batch function; with ``reference`` each result is also pickled there."""
    live = []
    original = grasp_scorer.grasp_features
    if capture_features:
        if len(episodes) != 1:
            raise ValueError("capture_features needs batches of one episode")

        def spy(inputs):
            out = original(inputs)
            live.append(out[0].clone())
            return out

        grasp_scorer.grasp_features = spy
    try:
        out = run_episode_records(episodes, record_data=record_data, **kw)
    finally:
        grasp_scorer.grasp_features = original
    if reference:
        Path(reference).mkdir(parents=True, exist_ok=True)
        for ep, res in zip(episodes, out, strict=True):
            ref = {"outcome": {k: v for k, v in res.items() if k != ARRAYS_KEY},
                   "arrays": res.get(ARRAYS_KEY), "live_features": live}  # fmt: skip
            (Path(reference) / f"{ep['episode_id']}.pkl").write_bytes(pickle.dumps(ref))
    return out
