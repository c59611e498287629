"""Tabulate ``torch-gpis evaluate`` records: success per object and source, failure reasons.

Usage: ``python scripts/episode_table.py OUT/episodes.jsonl [...]``. Reasons are grouped by
their text before the first parenthesis (the measured numbers differ per episode).
"""

from __future__ import annotations

import collections
import json
import sys
from pathlib import Path


def main(paths: list[str]) -> None:
    """Print the tables for the given episode files."""
    recs = [json.loads(line) for p in paths for line in Path(p).read_text().splitlines() if line]
    groups = collections.defaultdict(list)
    for r in recs:
        name = Path(r["object"]).parent.name if "/" in r["object"] else None
        obj = "dev set" if name and name.isdigit() else r["object"]
        groups[(obj, r["shape_source"])].append(r)
    print(f"{'object':>10} {'source':>14} {'n':>4} {'ok':>4} {'%':>6}  failure reasons")
    for (obj, src), rs in sorted(groups.items()):
        ok = sum(bool(r["success"]) for r in rs)
        why = collections.Counter(
            (r.get("failure_reason") or "").split(" (")[0] for r in rs if not r["success"]
        )
        reasons = "; ".join(f"{k} x{v}" for k, v in why.most_common())
        print(f"{obj:>10} {src:>14} {len(rs):4d} {ok:4d} {100 * ok / len(rs):6.1f}  {reasons}")
    wall = [r.get("wall_time", 0.0) for r in recs]
    if wall:
        print(f"mean episode wall time {sum(wall) / len(wall):.1f} s over {len(wall)} episodes")


if __name__ == "__main__":
    main(sys.argv[1:])
