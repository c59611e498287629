"""Shape similarity after 0..K exploratory touches, active (variance, integrated) against random.

The simulator's version of the paper's Fig. 6. For every object (one placement each, drawn as
``torch-gpis evaluate --placements 1 --base-seed S`` draws it) one ``camera+explore`` episode
with ``--touches K`` and ``record_data`` runs per touch policy (``variance``: the next-best
touch; ``integrated``: the touch that lowers the variance of the estimated surface most;
``random``: reachable points of the estimated surface in a random order). The grasp after
exploring is cut short (a few ticks per phase: this measures the exploration only). From each
episode's arrays the GP is rebuilt from the first look plus its first ``k`` touches
(:func:`~torch_gpis.evaluation.episode_gp.explore_prefix`, contacts and misses in the order
they were made) for k = 0..K, and its similarity ``(|E & T| - |E minus T|) / |T|`` against the
object's true shape is measured on a grid. The truth is what PyBullet collides with: the union
of the convex hulls of the mesh's parts, at the object's pose after it settled (the pose the
camera saw; evaluation may read ground truth, the episodes do not); the grid spans its box
2 cm wider, from the table top up. An episode that ran out of
reachable targets before K keeps its last estimate for the larger k.

Outputs in ``--out``: ``objects.jsonl`` (one line per object and policy, written as each
finishes; a rerun skips the lines there; an episode that failed before it finished exploring
has ``similarity`` None and its ``reason``, and its object leaves the paired comparison),
``data/*.npz`` (the episodes' arrays and explore
records), ``touch_similarity.json`` (the table, and per active policy the paired per-object
differences to random with how often each is ahead) and ``touch_similarity.png`` (median and
interquartile range per k and policy). ``--runs DIR ...`` adds a panel of the success rate
against ``--touches`` per policy from ``torch-gpis evaluate`` output folders (one touches value
and policy per run, so evaluate itself has nothing to plot over; they are read from the
records' ``extra``). Prints the table.

Example (the development set's first 20 objects; ``--explore-pad-filter before`` lets only
targets the pad faces compete, so exploring spends its budget, as docs/experiments.md measures
it)::

    python scripts/touch_similarity.py --objects random_urdfs:000-019 --explore-pad-filter before
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from torch_gpis.errors import InputDataError

POLICIES = ("variance", "integrated", "random")
#: The grasp after exploring, cut short (the measurement needs only the exploration).
SHORT = {"hold_time": 0.1, "max_reach_ticks": 5, "max_close_ticks": 5, "lift_time": 0.1,
         "lift_height": 0.01, "attempts": 1, "guard_retries": 0}  # fmt: skip


def _shape_meshes(shape, spec) -> list:
    """The convex solids `list[trimesh.Trimesh]` of one PyBullet collision shape, in its frame.

    ``shape`` is a row of ``getCollisionShapeData``: a URDF's primitive (box: full extents;
    sphere: radius; cylinder and capsule: length, radius) or mesh (the file's parts, scaled).
    """
    import pybullet as pb
    import trimesh

    kind, dims = shape[2], np.array(shape[3])
    if kind == pb.GEOM_BOX:
        return [trimesh.creation.box(extents=dims)]
    if kind == pb.GEOM_SPHERE:
        return [trimesh.creation.icosphere(subdivisions=4, radius=dims[0])]
    if kind == pb.GEOM_CYLINDER:
        return [trimesh.creation.cylinder(radius=dims[1], height=dims[0], sections=64)]
    if kind == pb.GEOM_CAPSULE:
        return [trimesh.creation.capsule(height=dims[0], radius=dims[1], count=[32, 32])]
    if kind != pb.GEOM_MESH:
        raise InputDataError(f"`spec`: {spec.kind!r} has a collision shape of PyBullet type {kind}")
    fname = shape[4].decode()
    if not Path(fname).is_file():
        # a mesh object (not a URDF) is one shape made from its file, which PyBullet's shape
        # data does not name
        fname = str(spec.resolve_path())
    loaded = trimesh.load(fname, force="scene", process=False)
    return [trimesh.Trimesh(np.asarray(g.vertices) * dims, g.faces).convex_hull
            for g in loaded.geometry.values()]  # fmt: skip


def true_shape(spec, scene_config=None):
    """The object's true shape: convex hulls `list[trimesh.Trimesh]` in the world, settled.

    PyBullet collides a dynamic mesh object as the convex hulls of its mesh's parts, and a
    URDF's primitives (boxes, spheres, cylinders, capsules) as they are; a point is inside when
    it is inside one of them. The paper's primitives are not supported (use a mesh).
    """
    import pybullet as pb

    from torch_gpis.sim.scene import Scene

    if spec.is_primitive:
        raise InputDataError(f"`spec`: a mesh object is needed, got {spec.kind!r}")
    scene = Scene(spec, scene_config)
    try:
        pos, quat = scene.object_start
        shapes = pb.getCollisionShapeData(scene.object_id, -1, physicsClientId=scene.client)
        aabb = np.array(pb.getAABB(scene.object_id, -1, physicsClientId=scene.client))
    finally:
        scene.close()
    parts = []
    for shape in shapes:
        local = np.eye(4)
        local[:3, :3] = np.array(pb.getMatrixFromQuaternion(shape[6])).reshape(3, 3)
        local[:3, 3] = shape[5]
        world = np.eye(4)
        world[:3, :3] = np.array(pb.getMatrixFromQuaternion(quat)).reshape(3, 3)
        world[:3, 3] = pos
        for m in _shape_meshes(shape, spec):
            m.apply_transform(world @ local)
            parts.append(m)
    lo = np.min([p.bounds[0] for p in parts], 0)
    hi = np.max([p.bounds[1] for p in parts], 0)
    # PyBullet's box of a turned compound is the box of its parts' turned boxes: it holds the
    # hulls' own box (a collision margin of a few mm aside)
    if (lo < aabb[0] - 0.002).any() or (hi > aabb[1] + 0.002).any():
        raise InputDataError(f"the rebuilt mesh's box {lo}, {hi} is outside PyBullet's {aabb}")
    return parts


def inside_parts(parts, points: torch.Tensor) -> torch.Tensor:
    """Inside any of the convex ``parts``, `(M,)` bool for points `(M, 3)`."""
    from torch_gpis.geometry import inside

    out = torch.zeros(points.shape[0], dtype=torch.bool)
    for p in parts:
        out |= inside(p, points)
    return out


def similarity_curve(data: dict, explore: dict, grid: torch.Tensor, truth: torch.Tensor,
                     touches: int) -> tuple[list[float], list[int], list[int]]:  # fmt: skip
    """Similarity after k = 0..touches touches, and the touch and free-space rows used."""
    from torch_gpis.evaluation.episode_gp import episode_posterior, explore_prefix
    from torch_gpis.geometry import similarity_from_inside

    sims, n_touch, n_free = [], [], []
    for k in range(touches + 1):
        cut = explore_prefix(data, explore, k)
        rows = (int(cut["touch_points"].shape[0]), int(cut["free_points"].shape[0]))
        if k and rows == (n_touch[-1], n_free[-1]):  # nothing new (no touch left): the same GP
            sims.append(sims[-1])
        else:
            post = episode_posterior(cut)
            with torch.no_grad():
                f = torch.cat([post.mean(c[None])[0] for c in grid.split(20000)])
            sims.append(float(similarity_from_inside(f < 0, truth, torch.float64)))
        n_touch.append(rows[0])
        n_free.append(rows[1])
    return sims, n_touch, n_free


def run_one(spec_dict: dict, policy: str, touches: int, resolution: int, out: Path,
            settings: dict | None = None) -> dict:  # fmt: skip
    """One object's episode under ``policy`` (``settings``: EpisodeConfig fields) and its curve."""
    from torch_gpis.geometry import grid_points
    from torch_gpis.sim.episode import EpisodeConfig, GraspEpisodes
    from torch_gpis.sim.scene import ObjectSpec

    spec = ObjectSpec(spec_dict["object"], position=tuple(spec_dict["position"]),
                      yaw=float(spec_dict["yaw"]))  # fmt: skip
    cfg = EpisodeConfig(shape_source="camera+explore", touches=touches, touch_policy=policy,
                        record_data=True, record_trajectory=False,
                        **{**SHORT, **(settings or {})})  # fmt: skip
    t0 = time.perf_counter()
    result = GraspEpisodes([spec], cfg, seeds=[int(spec_dict["seed"])]).run()
    wall = time.perf_counter() - t0
    o = result.outcomes[0]
    data = result.data[0]
    if o.explore is None or data is None or data["cam_points"].shape[0] == 0:
        return {**spec_dict, "policy": policy, "similarity": None, "reason": o.reason}
    if "end_tick" not in o.explore:  # the episode failed while it explored
        ex = o.explore
        return {**spec_dict, "policy": policy, "similarity": None, "reason": o.reason,
                "targets": len(ex["targets"]), "contacts": ex["contacts"]}  # fmt: skip
    parts = true_shape(spec)
    lo = np.min([p.bounds[0] for p in parts], 0) - 0.02
    lo[2] = cfg.scene.table_height  # the table is known: no estimate below its top counts
    hi = np.max([p.bounds[1] for p in parts], 0) + 0.02
    grid = grid_points(torch.tensor(lo), torch.tensor(hi), resolution)[0].reshape(-1, 3)
    truth = inside_parts(parts, grid)
    sims, n_touch, n_free = similarity_curve(data, o.explore, grid, truth, touches)
    name = f"{policy}_{Path(spec_dict['object']).stem}"
    (out / "data").mkdir(exist_ok=True)
    np.savez_compressed(out / "data" / f"{name}.npz", **data)
    (out / "data" / f"{name}.json").write_text(json.dumps(o.explore))
    return {**spec_dict, "policy": policy, "similarity": sims, "touch_rows": n_touch,
            "free_rows": n_free, "targets": len(o.explore["targets"]),
            "contacts": o.explore["contacts"], "episode_s": round(wall, 1)}  # fmt: skip


def paired(rows: list[dict], touches: int) -> dict:
    """Per active policy: its similarity minus random's per k, on the objects both measured.

    Returns ``{policy: {"n", "median_difference", "mean_difference", "policy_better",
    "random_better"}}`` (lists over k), for each policy other than random that has objects.
    """
    by: dict = {}
    for r in rows:
        if r["similarity"] is not None:
            by.setdefault(r["object"], {})[r["policy"]] = r["similarity"]
    out = {}
    for policy in POLICIES:
        if policy == "random":
            continue
        both = [v for v in by.values() if policy in v and "random" in v]
        if not both:
            continue
        d = np.array([v[policy] for v in both]) - np.array([v["random"] for v in both])
        d = d.reshape(-1, touches + 1)
        out[policy] = {"n": int(d.shape[0]), "median_difference": np.median(d, 0).tolist(),
                       "mean_difference": d.mean(0).tolist(),
                       "policy_better": (d > 1e-9).sum(0).tolist(),
                       "random_better": (d < -1e-9).sum(0).tolist()}  # fmt: skip
    return out


def table(rows: list[dict], touches: int) -> dict:
    """Median, quartiles and count per policy and k."""
    out = {}
    for policy in POLICIES:
        sims = np.array([r["similarity"] for r in rows
                         if r["policy"] == policy and r["similarity"] is not None])  # fmt: skip
        if sims.size == 0:
            continue
        q = np.quantile(sims, [0.25, 0.5, 0.75], axis=0)
        out[policy] = {"n": int(sims.shape[0]), "k": list(range(touches + 1)), "q25": q[0].tolist(),
                       "median": q[1].tolist(), "q75": q[2].tolist()}  # fmt: skip
    return out


def success_by_touches(runs: list[Path]) -> dict:
    """Success rate per policy and touches of ``camera+explore`` records of evaluate folders.

    A record's ``extra`` holds the run's ``touches`` and ``touch_policy`` when they were given
    (else the defaults, 4 and ``variance``).
    """
    from torch_gpis.evaluation import load_episodes

    acc: dict = {}
    for run in runs:
        for r in load_episodes(run):
            if r.get("shape_source") != "camera+explore":
                continue
            extra = r.get("extra") or {}
            policy = extra.get("touch_policy") or "variance"
            touches = int(extra["touches"]) if extra.get("touches") is not None else 4
            a = acc.setdefault(policy, {}).setdefault(touches, [0, 0])
            a[0], a[1] = a[0] + bool(r.get("success")), a[1] + 1
    return {p: {t: s / n for t, (s, n) in sorted(d.items())} for p, d in acc.items()}


def plot(summary: dict, success: dict | None, path: Path) -> None:
    from torch_gpis._optional import pyplot

    plt = pyplot()
    panels = 2 if success else 1
    fig, axes = plt.subplots(1, panels, figsize=(5.5 * panels, 4), squeeze=False)
    ax = axes[0, 0]
    for policy, s in summary.items():
        ax.plot(s["k"], s["median"], marker="o", label=f"{policy} (n={s['n']})")
        ax.fill_between(s["k"], s["q25"], s["q75"], alpha=0.2)
    ax.set_xlabel("touches")
    ax.set_ylabel("similarity to the true shape (median, IQR)")
    ax.legend()
    ax.grid(alpha=0.3)
    if success:
        ax = axes[0, 1]
        for policy, d in success.items():
            ax.plot(list(d), list(d.values()), marker="o", label=policy)
        ax.set_xlabel("touches")
        ax.set_ylabel("grasp success rate")
        ax.set_ylim(0, 1)
        ax.legend()
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from torch_gpis.evaluation import make_specs
    from torch_gpis.sim.objects import resolve_objects
    from torch_gpis.sim.scene import REACHABLE_X, REACHABLE_Y

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--objects", default="random_urdfs:000-019")
    parser.add_argument("--base-seed", type=int, default=21)
    parser.add_argument("--touches", type=int, default=10)
    parser.add_argument("--policies", nargs="+", choices=POLICIES, default=list(POLICIES))
    parser.add_argument("--resolution", type=int, default=48, help="grid cells per axis")
    parser.add_argument(
        "--explore-clearance",
        type=float,
        default=None,
        help="EpisodeConfig.explore_clearance (default the episodes' own)",
    )
    parser.add_argument(
        "--explore-choices",
        type=int,
        default=None,
        help="EpisodeConfig.explore_choices (default the episodes' own)",
    )
    parser.add_argument(
        "--explore-pad-filter",
        choices=("after", "before"),
        default=None,
        help="EpisodeConfig.explore_pad_filter (default the episodes' own, 'after')",
    )
    parser.add_argument("--runs", type=Path, nargs="*", default=[],
                        help="torch-gpis evaluate folders for the success panel")  # fmt: skip
    parser.add_argument("--out", type=Path, default=Path("results/touch_similarity"))
    args = parser.parse_args(argv)
    if args.touches < 1 or args.resolution < 8:
        parser.error("--touches must be >= 1 and --resolution >= 8")
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    log = args.out / "objects.jsonl"
    rows = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    done = {(r["object"], r["policy"]) for r in rows}
    specs = make_specs(resolve_objects(args.objects), 1, ["camera+explore"], 1,
                       (REACHABLE_X, REACHABLE_Y), base_seed=args.base_seed)  # fmt: skip
    settings = {
        k: v
        for k, v in (
            ("explore_clearance", args.explore_clearance),
            ("explore_choices", args.explore_choices),
            ("explore_pad_filter", args.explore_pad_filter),
        )
        if v is not None
    }
    for s in specs:
        d = {"object": s.object, "position": list(s.position), "yaw": s.yaw, "seed": s.seed}
        for policy in args.policies:
            if (s.object, policy) in done:
                continue
            row = run_one(d, policy, args.touches, args.resolution, args.out, settings)
            rows.append(row)
            with log.open("a") as fh:
                fh.write(json.dumps(row) + "\n")
            sims = row["similarity"] or [float("nan")]
            why = f" ({row['reason']})" if row["similarity"] is None else ""
            print(f"{Path(s.object).stem} {policy:8} targets {row.get('targets')} similarity "
                  f"k=0 {sims[0]:.3f} k={args.touches} {sims[-1]:.3f} "
                  f"({row.get('episode_s')} s){why}", flush=True)  # fmt: skip
    summary = table(rows, args.touches)
    pairs = paired(rows, args.touches)
    success = success_by_touches(args.runs) if args.runs else None
    result = {"similarity": summary, "paired": pairs, "success": success}
    (args.out / "touch_similarity.json").write_text(json.dumps(result, indent=2))
    plot(summary, success, args.out / "touch_similarity.png")
    head = " ".join(f"{p + ' median [IQR]':>28}" for p in summary)
    head += "".join(f"  {p[:3]}-ran: median mean ahead" for p in pairs)
    print(f"{'k':>3} {head}")
    for k in range(args.touches + 1):
        cells = [f"{s['median'][k]:8.3f} [{s['q25'][k]:.3f}, {s['q75'][k]:.3f}]" for s in
                 summary.values()]  # fmt: skip
        extra = "".join(
            f"  {d['median_difference'][k]:+.3f} {d['mean_difference'][k]:+.3f} "
            f"{d['policy_better'][k]:>3}/{d['random_better'][k]:<3}"
            for d in pairs.values()
        )
        print(f"{k:>3} " + " ".join(f"{c:>28}" for c in cells) + extra)
    print("objects: " + ", ".join(f"{p} {s['n']}" for p, s in summary.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
