"""Success of ``torch-gpis evaluate`` records by the size of the object as it settled.

Evaluation only (simulator ground truth, which no episode reads): every record's object is
placed as its episode placed it (:func:`~torch_gpis.sim.batch.record_object`, a fresh
:class:`~torch_gpis.sim.scene.Scene`, settled on the table) and its collision geometry (box,
sphere, cylinder or mesh hull vertices, in the world) gives three sizes:

- ``height``: its top above the table top;
- ``width``: the smallest horizontal width, the narrowest gap between two parallel vertical
  planes that hold it (rotating calipers on the 2-D hull, so it does not depend on the yaw);
- ``length``: the largest horizontal extent (the 2-D hull's diameter).

Printed: success and the failure reasons per band of each size, and, per way an attempt failed,
how often the next attempt of the same episode lifted (``grasp_attempts``). ``--out`` writes the
sizes per episode and the tables as JSON (a rerun reads the sizes back instead of settling the
objects again)::

    python scripts/success_by_size.py results/dev/episodes.jsonl --out results/dev/sizes.json
"""

from __future__ import annotations

import argparse
import collections
import json
import re
from pathlib import Path

import numpy as np
import pybullet as pb
from scipy.spatial import ConvexHull

from torch_gpis.errors import InputDataError
from torch_gpis.sim.batch import record_object
from torch_gpis.sim.scene import Scene

#: Band edges (metres) of each size.
BANDS = {
    "height": (0.0, 0.02, 0.03, 0.045, 0.08, 1.0),
    "width": (0.0, 0.02, 0.03, 0.045, 0.08, 1.0),
    "length": (0.0, 0.045, 0.08, 0.12, 0.16, 1.0),
}


def _unit_circle(n: int = 32) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([np.cos(a), np.sin(a)], 1)


def _local_vertices(shape) -> np.ndarray:
    """Vertices `(V, 3)` in the shape's own frame of one ``getCollisionShapeData`` entry."""
    kind, dims, name = shape[2], np.array(shape[3]), shape[4].decode()
    if kind == pb.GEOM_BOX:
        return np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * dims / 2
    if kind == pb.GEOM_SPHERE:  # a sphere's horizontal extent is its equator, its top the pole
        c = _unit_circle() * dims[0]
        return np.vstack([np.c_[c, np.zeros(len(c))], [[0, 0, dims[0]], [0, 0, -dims[0]]]])
    if kind in (pb.GEOM_CYLINDER, pb.GEOM_CAPSULE):  # dims: length, radius
        c, h = _unit_circle() * dims[1], dims[0] / 2 + (dims[1] if kind == pb.GEOM_CAPSULE else 0)
        return np.vstack([np.c_[c, np.full(len(c), -h)], np.c_[c, np.full(len(c), h)]])
    if kind == pb.GEOM_MESH:
        import trimesh

        loaded = trimesh.load(name, force="scene", process=False)
        return np.vstack([np.asarray(g.vertices) for g in loaded.geometry.values()]) * dims
    raise InputDataError(f"the object's collision geometry type {kind} is not supported")


def settled_vertices(record: dict) -> tuple[np.ndarray, float]:
    """The object's collision vertices `(V, 3)` in the world, settled, and the table height."""
    scene = Scene(record_object(record))
    try:
        pos, quat = scene.object_start
        shapes = pb.getCollisionShapeData(scene.object_id, -1, physicsClientId=scene.client)
        if not shapes:
            raise InputDataError(f"{record['object']!r} has no collision geometry")
        world_rot = np.array(pb.getMatrixFromQuaternion(quat)).reshape(3, 3)
        out = []
        for s in shapes:
            local_rot = np.array(pb.getMatrixFromQuaternion(s[6])).reshape(3, 3)
            v = _local_vertices(s) @ local_rot.T + np.array(s[5])
            out.append(v @ world_rot.T + pos)
        return np.vstack(out), float(scene.config.table_height)
    finally:
        scene.close()


def sizes(vertices: np.ndarray, table_height: float) -> dict[str, float | None]:
    """``height``, ``width`` (smallest caliper width) and ``length`` (diameter) in metres.

    All None when the geometry is unusable (no finite vertex) or the object is not on the table
    (it fell through it while settling, as a sub-centimetre mesh can).
    """
    vertices = vertices[np.isfinite(vertices).all(1)]
    if len(vertices) < 3 or vertices[:, 2].max() < table_height:
        return dict.fromkeys(("height", "width", "length"))
    xy = vertices[:, :2]
    hull = xy[ConvexHull(xy).vertices]
    edges = np.roll(hull, -1, 0) - hull
    normals = np.stack([-edges[:, 1], edges[:, 0]], 1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    proj = hull @ normals.T  # (V, E): every hull vertex on every edge's normal
    width = float((proj.max(0) - proj.min(0)).min())
    length = float(np.linalg.norm(hull[:, None] - hull[None], axis=-1).max())
    return {"height": float(vertices[:, 2].max() - table_height), "width": width,
            "length": length}  # fmt: skip


def _reason(text: str | None) -> str:
    return "lifted" if text is None else re.sub(r"\s*\(.*?\)", "", text)


def band_table(records: list[dict], size_of: dict[str, dict]) -> dict[str, list[dict]]:
    """Per size and band: episodes, successes and the failure reasons counted."""
    out = {}
    for key, edges in BANDS.items():
        rows = []
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            rs = [r for r in records if size_of[r["episode_id"]][key] is not None
                  and lo <= size_of[r["episode_id"]][key] < hi]  # fmt: skip
            why = collections.Counter(_reason(r.get("failure_reason")) for r in rs
                                      if not r["success"])  # fmt: skip
            rows.append({"from": lo, "to": hi, "n": len(rs),
                         "success": sum(bool(r["success"]) for r in rs),
                         "failures": dict(why.most_common())})  # fmt: skip
        out[key] = rows
    return out


def next_attempt(records: list[dict]) -> dict[str, dict]:
    """Per way an attempt failed: how many were followed by another attempt, and its lifts."""
    out = collections.defaultdict(lambda: {"followed": 0, "next_lifted": 0})
    for r in records:
        attempts = r.get("grasp_attempts") or []
        for a, b in zip(attempts[:-1], attempts[1:], strict=False):
            row = out[_reason(a.get("reason"))]
            row["followed"] += 1
            row["next_lifted"] += b.get("reason") is None
    return dict(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("episodes", nargs="+", type=Path, help="evaluate episodes.jsonl files")
    p.add_argument("--out", type=Path, default=None, help="JSON of the sizes and the tables")
    args = p.parse_args(argv)
    records = [json.loads(line) for f in args.episodes
               for line in f.read_text().splitlines() if line.strip()]  # fmt: skip
    if not records:
        raise SystemExit("no episode records in the given files")
    known = {}
    if args.out is not None and args.out.is_file():
        known = json.loads(args.out.read_text()).get("sizes", {})
    size_of = {}
    for r in records:
        eid = r["episode_id"]
        size_of[eid] = known.get(eid) or {"object": r["object"], **sizes(*settled_vertices(r))}
    bands, follow = band_table(records, size_of), next_attempt(records)
    ok = sum(bool(r["success"]) for r in records)
    unknown = [r for r in records if size_of[r["episode_id"]]["height"] is None]
    print(f"{len(records)} episodes, {ok} lifted ({100 * ok / len(records):.1f} %); size unknown "
          f"(no usable geometry or not on the table): {len(unknown)}, "
          f"{sum(bool(r['success']) for r in unknown)} lifted")  # fmt: skip
    for key, rows in bands.items():
        print(f"\n{key} (cm)   n  lifted      failures")
        for row in rows:
            if row["n"]:
                why = "; ".join(f"{k} x{v}" for k, v in row["failures"].items())
                share = 100 * row["success"] / row["n"]
                print(f"{100 * row['from']:4.1f}-{100 * row['to']:5.1f} {row['n']:4d} "
                      f"{row['success']:4d} ({share:5.1f} %)  {why}")  # fmt: skip
    print("\nafter a failed attempt        followed  next attempt lifted")
    for why, row in sorted(follow.items(), key=lambda kv: -kv[1]["followed"]):
        share = 100 * row["next_lifted"] / row["followed"]
        print(f"{why:30s} {row['followed']:8d}  {row['next_lifted']:4d} ({share:.0f} %)")
    if args.out is not None:
        args.out.write_text(json.dumps({"sizes": size_of, "bands": bands, "next_attempt": follow},
                                       indent=1))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
