"""``torch-gpis evaluate``: many grasp episodes, batched, resumable, on local workers or Ray.

Episodes = objects x placements x shape sources x seeds. Results are appended to
``--out/episodes.jsonl`` as batches finish (``--resume`` runs exactly the missing ones); at the
end ``summary.json`` (success rate with 95 % Wilson intervals, overall, per object, per shape
source), a printed table and plots are written. Load the records for learning with
:func:`torch_gpis.evaluation.load_episodes`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from torch_gpis.errors import InputDataError

PAPER_OBJECTS = ("box", "cylinder", "ball")
DEFAULT_EPISODE_FN = "torch_gpis.sim.batch:run_episode_records"
MESH_SUFFIXES = (".urdf", ".obj", ".stl", ".ply")


def resolve_objects(spec: str) -> list[str]:
    """Comma-separated paper object names, URDF/mesh files or folders of them.

    A folder expands to its object files (sorted); ``pybullet_data/<sub>`` is looked up in the
    installed ``pybullet_data`` package when it is not a local path.
    """
    out: list[str] = []
    for item in (s.strip() for s in spec.split(",")):
        if not item:
            continue
        if item in PAPER_OBJECTS:
            out.append(item)
            continue
        p = Path(item)
        if not p.exists() and item.startswith("pybullet_data"):
            try:
                import pybullet_data
            except ImportError as exc:
                raise InputDataError(f"{item!r} needs pybullet (the sim extra)") from exc
            p = Path(pybullet_data.getDataPath()) / item.split("/", 1)[-1]
        if p.is_dir():
            files = sorted(str(f) for f in p.iterdir() if f.suffix.lower() in MESH_SUFFIXES)
            if not files:
                raise InputDataError(f"`--objects` folder {p} holds no {MESH_SUFFIXES} files")
            out += files
        elif p.is_file():
            out.append(str(p))
        else:
            raise InputDataError(
                f"`--objects` item {item!r} is neither one of {PAPER_OBJECTS} nor a file/folder"
            )
    if not out:
        raise InputDataError("`--objects` names no object")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``torch-gpis evaluate``."""
    parser.add_argument(
        "--objects",
        default="box,cylinder,ball",
        help="comma-separated: box, cylinder, ball, URDF/mesh files, folders",
    )
    parser.add_argument("--placements", type=int, default=10, help="placements per object")
    parser.add_argument(
        "--shape-source",
        nargs="+",
        default=["parametric", "camera+touch"],
        help="shape sources to compare",
    )
    parser.add_argument("--seeds", type=int, default=1, help="seeds per placement and source")
    parser.add_argument("--batch", type=int, default=8, help="environments per worker call")
    parser.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    parser.add_argument("--backend", choices=("local", "ray"), default="local")
    parser.add_argument("--ray-address", default=None, help="Ray cluster (default: local)")
    parser.add_argument("--out", type=Path, default=Path("results/evaluate"))
    parser.add_argument("--resume", action="store_true", help="finish an interrupted run")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds per batch")
    parser.add_argument("--base-seed", type=int, default=0, help="seed of the placements")
    parser.add_argument(
        "--region",
        type=float,
        nargs=4,
        metavar=("X0", "X1", "Y0", "Y1"),
        default=None,
        help="table region for placements (default: the scene's)",
    )
    parser.add_argument(
        "--episode-fn",
        default=DEFAULT_EPISODE_FN,
        help="batch function 'module:function' (advanced)",
    )
    parser.add_argument("--no-progress", action="store_true")


def _region(args) -> tuple[tuple[float, float], tuple[float, float]]:
    if args.region is not None:
        x0, x1, y0, y1 = args.region
        return (x0, x1), (y0, y1)
    from torch_gpis.sim.scene import REACHABLE_X, REACHABLE_Y

    return REACHABLE_X, REACHABLE_Y


def run(args: argparse.Namespace) -> int:
    """Run the evaluation; returns the exit code."""
    from torch_gpis.evaluation import format_table, make_specs, run_evaluation, summarize
    from torch_gpis.evaluation.summary import plot

    specs = make_specs(
        resolve_objects(args.objects),
        args.placements,
        list(args.shape_source),
        args.seeds,
        _region(args),
        base_seed=args.base_seed,
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    records = run_evaluation(
        specs,
        args.episode_fn,
        out,
        batch_size=args.batch,
        workers=args.workers,
        backend=args.backend,
        ray_address=args.ray_address,
        resume=args.resume,
        timeout=args.timeout,
        progress=not args.no_progress,
    )
    summary = summarize(records)
    summary["parameters"] = {
        k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    plot(records, summary, out)
    print(format_table(summary))
    print(f"{summary['episodes']} episodes; results in {out}")
    return 0
