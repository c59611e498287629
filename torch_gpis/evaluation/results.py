"""The append-only results file (JSON lines, one episode per line)."""

from __future__ import annotations

import json
import os
from pathlib import Path


class ResultsFile:
    """``episodes.jsonl``: each finished episode is appended and flushed to disk at once.

    A run killed at any moment loses at most the episodes in flight: a line is written whole
    with one ``write`` call and ``fsync``-ed; a torn last line (killed mid-write) is dropped on
    :meth:`load`. Duplicates (an episode written twice) keep the first record.

    Args:
        path: The file.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)

    def load(self, repair: bool = True) -> dict[str, dict]:
        """Records by ``episode_id``; with ``repair`` a torn trailing line is cut off the file."""
        if not self.path.exists():
            return {}
        records: dict[str, dict] = {}
        good_bytes = 0
        with open(self.path, "rb") as fh:
            for raw in fh:
                try:
                    rec = json.loads(raw)
                except json.JSONDecodeError:
                    break  # torn line: only the last one can be, since lines are written whole
                if not raw.endswith(b"\n"):
                    break
                good_bytes += len(raw)
                records.setdefault(rec["episode_id"], rec)
        if repair and good_bytes < self.path.stat().st_size:
            with open(self.path, "r+b") as fh:
                fh.truncate(good_bytes)
        return records

    def append(self, records: list[dict]) -> None:
        """Append records, one line each, and force them to disk."""
        if not records:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        data = "".join(json.dumps(r, sort_keys=True) + "\n" for r in records).encode()
        with open(self.path, "ab") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
