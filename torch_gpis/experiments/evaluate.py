"""``torch-gpis evaluate``: many grasp episodes, batched, resumable, on local workers or Ray.

Episodes = objects x placements x shape sources x seeds. Results are appended to
``--out/episodes.jsonl`` as batches finish (``--resume`` runs exactly the missing ones); at the
end ``summary.json`` (success rate with 95 % Wilson intervals, overall, per object, per shape
source), a printed table and plots are written. Load the records for learning with
:func:`torch_gpis.evaluation.load_episodes`; with ``--record-data`` every episode's arrays
(what it perceived and did) go to ``--out/data/*.npz``, read by
:class:`torch_gpis.evaluation.GraspDataset`.
"""

from __future__ import annotations

import argparse
import inspect
import json
from pathlib import Path

import torch

from torch_gpis._optional import require
from torch_gpis.errors import InputDataError
from torch_gpis.experiments import _args

DEFAULT_EPISODE_FN = "torch_gpis.sim.batch:run_episode_records"


def _objects(text: str) -> list[str]:
    from torch_gpis.sim.objects import resolve_objects

    try:
        return resolve_objects(text)
    except InputDataError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``torch-gpis evaluate``."""
    from torch_gpis.sim.batch import SOURCE_ALIASES
    from torch_gpis.sim.perception import SHAPE_SOURCES

    parser.add_argument(
        "--objects", type=_objects, default="box,cylinder,ball",
        help="comma-separated: box, cylinder, ball, paper, .urdf/.obj/.stl files (also relative "
        "to pybullet_data), folders, ranges FOLDER:A-B such as random_urdfs:000-299",
    )  # fmt: skip
    parser.add_argument(
        "--only", type=_objects, default=None, metavar="OBJECTS",
        help="run only these objects' episodes of --objects (same syntax; the placements stay "
        "those of the whole --objects list, so a run of a part pairs with a run of the whole)",
    )  # fmt: skip
    parser.add_argument("--placements", type=_args.positive_int, default=10,
                        help="placements per object")  # fmt: skip
    parser.add_argument(
        "--shape-source", nargs="+", choices=[*SHAPE_SOURCES, *SOURCE_ALIASES],
        default=["parametric", "camera+touch"], metavar="SOURCE",
        help=f"shape sources to compare: {', '.join(SHAPE_SOURCES)} (aliases: "
        f"{', '.join(f'{k}={v}' for k, v in SOURCE_ALIASES.items())})",
    )  # fmt: skip
    parser.add_argument("--seeds", type=_args.positive_int, default=1,
                        help="seeds per placement and source")  # fmt: skip
    parser.add_argument("--batch", type=_args.positive_int, default=8,
                        help="environments per worker call")  # fmt: skip
    parser.add_argument("--workers", type=_args.positive_int, default=1,
                        help="parallel worker processes")  # fmt: skip
    parser.add_argument("--backend", choices=("local", "ray"), default="local")
    parser.add_argument("--ray-address", default=None, help="Ray cluster (default: local)")
    parser.add_argument("--out", type=Path, default=Path("results/evaluate"))
    parser.add_argument("--resume", action="store_true", help="finish an interrupted run")
    parser.add_argument("--timeout", type=_args.positive, default=1800.0,
                        help="seconds per batch")  # fmt: skip
    parser.add_argument("--base-seed", type=_args.nonnegative_int, default=0,
                        help="seed of the placements")  # fmt: skip
    parser.add_argument(
        "--region", type=_args.finite, nargs=4, metavar=("X0", "X1", "Y0", "Y1"), default=None,
        help="table region for placements (default and limit with the simulator's episodes: the "
        "reachable region x in [0.45, 0.65], |y| <= 0.15)",
    )  # fmt: skip
    parser.add_argument(
        "--episode-fn",
        default=DEFAULT_EPISODE_FN,
        help="batch function 'module:function' (advanced)",
    )
    parser.add_argument(
        "--record-data", action="store_true",
        help="also keep what each episode perceived and did (camera observations, touches, "
        "joints, lift-off contacts) in per-batch sidecars OUT/data/*.npz, for learning",
    )  # fmt: skip
    parser.add_argument("--no-progress", action="store_true")
    from torch_gpis.experiments.grasp import EPISODE_DEVICE, add_episode_options

    add_episode_options(parser)
    _args.add_device(parser, EPISODE_DEVICE + "; the local workers share the device")


def validate(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Checks across options, in the parent process before any worker starts."""
    from torch_gpis.evaluation.runner import RESULTS_NAME, load_function
    from torch_gpis.sim.scene import REACHABLE_X, REACHABLE_Y

    if args.region is not None:
        x0, x1, y0, y1 = args.region
        if not (x0 < x1 and y0 < y1):
            parser.error(f"argument --region: need X0 < X1 and Y0 < Y1, got {args.region}")
        if args.episode_fn == DEFAULT_EPISODE_FN:  # the simulator's documented region
            for name, v, lim in (("X0", x0, REACHABLE_X), ("X1", x1, REACHABLE_X),
                                 ("Y0", y0, REACHABLE_Y), ("Y1", y1, REACHABLE_Y)):  # fmt: skip
                _args.check_in(parser, f"--region {name}", v, lim)
    try:
        fn = load_function(args.episode_fn)
    except InputDataError as exc:
        parser.error(f"argument --episode-fn: {exc}")
    if args.backend == "ray":
        require("ray", extra="ray")
    elif args.ray_address is not None:
        parser.error("argument --ray-address: needs --backend ray")
    from torch_gpis.experiments.grasp import check_device, check_scorer

    check_device(parser, args)
    if _device(args) is not None and "device" not in inspect.signature(fn).parameters:
        parser.error(f"argument --device: {args.episode_fn} takes no `device` (only cpu)")
    from torch_gpis.sim.batch import SOURCE_ALIASES

    check_scorer(parser, args, [SOURCE_ALIASES.get(s, s) for s in args.shape_source])
    if args.only is not None and not set(args.only) & set(args.objects):
        parser.error("argument --only: none of these objects is in --objects")
    _args.check_out(parser, "--out", args.out)
    if (args.out / RESULTS_NAME).exists() and not args.resume:
        parser.error(
            f"argument --out: {args.out / RESULTS_NAME} exists; pass --resume or another --out"
        )


def _device(args: argparse.Namespace) -> str | None:
    """The batch function's ``device``: None on the cpu (a custom batch function needs none)."""
    return None if args.device == torch.device("cpu") else str(args.device)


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
    from torch_gpis.experiments.grasp import episode_options

    specs = make_specs(
        list(args.objects),
        args.placements,
        list(args.shape_source),
        args.seeds,
        _region(args),
        base_seed=args.base_seed,
        extra=episode_options(args) or None,  # none given: the episode ids stay as before
    )
    if args.only is not None:  # placements drawn over the whole list, then the part kept
        only = set(args.only)
        specs = [s for s in specs if s.object in only]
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
        record_data=args.record_data,
        device=_device(args),
    )
    summary = summarize(records)
    summary["parameters"] = {
        k: (str(v) if isinstance(v, (Path, torch.device)) else v) for k, v in vars(args).items()
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    plot(records, summary, out)
    print(format_table(summary))
    print(f"{summary['episodes']} episodes; results in {out}")
    return 0
