"""Episode arrays of a ``--record-data`` run: one compressed ``.npz`` sidecar per batch.

A batch function may return, in each result dict, a dict of numpy arrays under
:data:`ARRAYS_KEY` (the grasp episodes do with ``record_data``: camera observations, touches,
joints, lift-off contacts; docs/evaluation.md#episode-data). The runner, in the one process
that writes ``episodes.jsonl``, takes them out of the records and writes them to
``data/batch-<first episode id>.npz`` (keys ``<episode id>/<field>``), *before* it appends the
batch's records, which then name the file in ``data_file``. So:

- arrays travel back with the results (pickled by the process pool or Ray's object store) and
  no worker needs the output folder: a Ray cluster without a shared file system works, and a
  worker killed or timed out mid-batch leaves no file behind;
- a file is written to a temporary name, synced and renamed, so it is whole or absent;
- a run killed after a sidecar but before its records leaves a file no record names; a torn
  last record leaves an episode in a file its (dropped) record no longer names. On resume
  :func:`prune` deletes and rewrites those, before the missing episodes run again, so every
  episode that has a record has its arrays exactly once, in the file its record names.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

#: Result key of an episode's arrays (the grasp batch function's ``sim.batch.ARRAYS_KEY``).
ARRAYS_KEY = "_arrays"
#: Folder of the sidecars, inside the output folder.
DATA_DIR = "data"


def _save(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` to ``path`` whole or not at all (temporary file, fsync, rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def write_batch(out: str | os.PathLike, records: list[dict]) -> None:
    """Move the arrays of a batch's records into its sidecar; the records name the file.

    Records without arrays (a failed batch, or a run without ``record_data``) are left as
    they are. Called before the records are appended to ``episodes.jsonl``.
    """
    arrays = {}
    for r in records:
        a = r.pop(ARRAYS_KEY, None)
        if a is not None:
            arrays.update({f"{r['episode_id']}/{k}": np.asarray(v) for k, v in a.items()})
    if not arrays:
        return
    name = f"{DATA_DIR}/batch-{records[0]['episode_id']}.npz"
    _save(Path(out) / name, arrays)
    for r in records:
        if any(k.startswith(f"{r['episode_id']}/") for k in arrays):
            r["data_file"] = name


def _episode_ids(path: Path) -> set[str]:
    with zipfile.ZipFile(path) as z:
        return {n.split("/", 1)[0] for n in z.namelist()}


def prune(out: str | os.PathLike, records: dict[str, dict]) -> int:
    """Make the sidecars hold exactly the episodes whose records name them.

    Deletes temporary files and sidecars no record names, and rewrites a sidecar that holds
    episodes whose records name another file or are missing.

    Args:
        out: The output folder.
        records: The records by episode id (:meth:`ResultsFile.load`).

    Returns:
        The number of files deleted or rewritten.
    """
    folder = Path(out) / DATA_DIR
    if not folder.is_dir():
        return 0
    named: dict[str, set[str]] = {}
    for eid, r in records.items():
        if r.get("data_file"):
            named.setdefault(r["data_file"], set()).add(eid)
    changed = 0
    for path in sorted(folder.iterdir()):
        keep = named.get(f"{DATA_DIR}/{path.name}", set())
        if path.suffix != ".npz" or not keep:
            path.unlink()
            changed += 1
            continue
        try:
            held = _episode_ids(path)
        except zipfile.BadZipFile:  # cannot happen with _save; the records name it, so say so
            raise RuntimeError(f"sidecar {path} is damaged") from None
        if held - keep:
            with np.load(path) as z:
                _save(path, {k: z[k] for k in z.files if k.split("/", 1)[0] in keep})
            changed += 1
    return changed


def load_episode_data(out: str | os.PathLike, record: dict) -> dict[str, np.ndarray]:
    """The arrays of one episode, from the sidecar its record names.

    Raises:
        KeyError: The record has no ``data_file`` (a run without ``--record-data``, or an
            episode whose batch failed), or the file lacks the episode.
    """
    name = record.get("data_file")
    if not name:
        raise KeyError(f"episode {record['episode_id']} has no recorded data")
    prefix = f"{record['episode_id']}/"
    with np.load(Path(out) / name) as z:
        out_ = {k[len(prefix) :]: z[k] for k in z.files if k.startswith(prefix)}
    if not out_:
        raise KeyError(f"{name} holds no data of episode {record['episode_id']}")
    return out_
