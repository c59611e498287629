"""The first look's shape: the camera GP's similarity to the truth, with and without free space.

For every object (one placement each, drawn as ``torch-gpis evaluate --placements 1
--base-seed S`` draws it, with the episodes' camera seed) the scene is built as a
``camera+explore`` episode builds it (the arm parked out of view), rendered once, and the
class-free camera GP (:func:`~torch_gpis.sim.camera_gp.camera_estimate`) is built from that one
view in three variants:

* ``plain``: without what the depth image shows about free space around the object
  (``carve=False, footprint=False``, the estimate before those were added);
* ``carve``: with the space the camera saw through (mirrored points there dropped, free
  points around the object added);
* ``full``: ``carve`` and the prior's footprint on the table (the episodes' default).

Each is compared with the true shape on a ``--resolution``^3 grid (48) spanning the object's
box 2 cm wider, from the table up: ``(|E & T| - |E minus T|) / |T|``. The truth is what
PyBullet collides with (a mesh's convex parts, a primitive's own shape) at the pose the camera
saw; the measurement reads it, the estimate does not. The grasp episodes' success follows this
figure (docs/experiments.md).

Writes ``--out`` (JSON lines, one per object, as each finishes; a rerun skips the objects
there) and prints per variant the median, mean, 10th percentile and the count below 0.3, and
against ``plain`` how many objects got better and worse by more than 0.02. ``--shard K N``
measures a part of the list; the parts' files concatenated and run again print the whole table.

Example (the development set's first 150 objects)::

    python scripts/camera_similarity.py --objects random_urdfs:000-149 --base-seed 71 \\
        --out camera_similarity.jsonl
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

# the ground truth of meshes is touch_similarity's (this folder)
sys.path.insert(0, str(Path(__file__).resolve().parent))

VARIANTS = {"plain": (False, False), "carve": (True, False), "full": (True, True)}


def truth_parts(spec, scene):
    """The object's true shape `list[trimesh.Trimesh]` in the world at ``scene``'s start pose."""
    import pybullet as pb
    import trimesh
    from touch_similarity import true_shape

    if not spec.is_primitive:
        return true_shape(spec)
    pos, quat = scene.object_start
    pose = np.eye(4)
    pose[:3, :3] = np.array(pb.getMatrixFromQuaternion(quat)).reshape(3, 3)
    pose[:3, 3] = pos
    size = scene.obj.size
    if spec.kind == "box":
        return [trimesh.creation.box(extents=size, transform=pose)]
    if spec.kind == "cylinder":
        return [trimesh.creation.cylinder(radius=size[0], height=size[1], transform=pose)]
    ball = trimesh.creation.icosphere(subdivisions=4, radius=size[0])
    return [ball.apply_transform(pose)]


def measure(spec, seed: int, resolution: int = 48) -> dict:
    """One object's similarity and seconds per variant, or ``reason`` where the view failed."""
    from touch_similarity import inside_parts

    from torch_gpis.control.robot import Robot
    from torch_gpis.errors import InputDataError
    from torch_gpis.geometry import grid_points, similarity_from_inside
    from torch_gpis.sim.camera import observe
    from torch_gpis.sim.camera_gp import batch_estimates, camera_estimate
    from torch_gpis.sim.episode import EpisodeConfig
    from torch_gpis.sim.scene import Scene

    cfg = EpisodeConfig(shape_source="camera+explore")
    camera = replace(cfg.camera, max_points=0)  # as a GP episode's: the estimator picks points
    robot = Robot()
    scene = Scene(spec, cfg.scene, robot=robot)
    try:
        park = robot.home()
        park[:7] = 0.0  # arm upright, out of the camera's view, as the episodes park it
        scene.reset_robot(park)
        try:
            obs, frame = observe(scene, camera, torch.Generator().manual_seed(seed))
        except InputDataError as exc:  # e.g. an object the camera does not see
            return {"reason": str(exc)}
        parts = truth_parts(spec, scene)
        body = scene.object_id
    finally:
        scene.close()
    lo = np.min([p.bounds[0] for p in parts], 0) - 0.02
    lo[2] = cfg.scene.table_height  # the table is known: nothing below it counts
    hi = np.max([p.bounds[1] for p in parts], 0) + 0.02
    grid = grid_points(torch.tensor(lo), torch.tensor(hi), resolution)[0].reshape(-1, 3)
    truth = inside_parts(parts, grid)
    out = {}
    for name, (carve, footprint) in VARIANTS.items():
        t0 = time.perf_counter()
        est = camera_estimate(
            obs, frame, body, camera, cfg.scene.table_height,
            max_points=cfg.gp_max_points, carve=carve, footprint=footprint,
        )  # fmt: skip
        post = batch_estimates([est])
        with torch.no_grad():
            f = torch.cat([post.mean(c[None])[0] for c in grid.split(20000)])
        out[name] = float(similarity_from_inside(f < 0, truth, torch.float64))
        out[f"{name}_s"] = round(time.perf_counter() - t0, 2)
    return out


def summary(rows: list[dict]) -> str:
    """The table printed: per variant its distribution over the objects that were seen."""
    lines = [f"{len(rows)} objects, {sum('reason' in r for r in rows)} not seen"]
    rows = [r for r in rows if "reason" not in r]
    if not rows:
        return lines[0]
    base = np.array([r["plain"] for r in rows])
    for name in VARIANTS:
        v = np.array([r[name] for r in rows])
        d = v - base
        s = np.mean([r[f"{name}_s"] for r in rows])
        lines.append(
            f"{name:6s} median {np.median(v):.3f}  mean {v.mean():.3f}  p10 "
            f"{np.percentile(v, 10):.3f}  below 0.3: {(v < 0.3).sum():3d}  vs plain: "
            f"{(d > 0.02).sum()} better, {(d < -0.02).sum()} worse  ({s:.1f} s per estimate)"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from torch_gpis.evaluation import make_specs
    from torch_gpis.sim.batch import record_object
    from torch_gpis.sim.objects import resolve_objects
    from torch_gpis.sim.scene import REACHABLE_X, REACHABLE_Y

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--objects", default="random_urdfs:000-019")
    parser.add_argument("--base-seed", type=int, default=71)
    parser.add_argument("--out", default="camera_similarity.jsonl")
    parser.add_argument("--resolution", type=int, default=48, help="grid cells per axis")
    parser.add_argument(
        "--shard", type=int, nargs=2, default=(0, 1), metavar=("K", "N"),
        help="measure every N-th object from the K-th (placements stay those of the whole list)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.resolution < 8:
        parser.error("--resolution must be >= 8")
    k, n = args.shard
    if not 0 <= k < n:
        parser.error(f"--shard needs 0 <= K < N, got {k} {n}")
    torch.set_num_threads(1)
    specs = make_specs(resolve_objects(args.objects), 1, ["camera+explore"], 1,
                       (REACHABLE_X, REACHABLE_Y), base_seed=args.base_seed)  # fmt: skip
    specs = specs[k::n]
    out = Path(args.out)
    rows = [json.loads(line) for line in out.read_text().splitlines()] if out.exists() else []
    done = {r["object"] for r in rows}
    for s in specs:
        if s.object in done:
            continue
        d = s.to_dict()
        row = {"object": s.object, **measure(record_object(d), int(d["seed"]), args.resolution)}
        rows.append(row)
        with out.open("a") as fh:
            fh.write(json.dumps(row) + "\n")
    print(summary(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
