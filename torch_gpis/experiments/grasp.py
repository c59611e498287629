"""``torch-gpis grasp``: simulated grasp-and-lift episodes in PyBullet (the paper's Sec. IV-B).

World frame: the arm base at the origin, x pointing at the table, z up; the table top at
``--table-height`` (default 0 m). Reachable table region (object centres): x in [0.45, 0.65] m,
|y| <= 0.15 m; the default position is its middle, (0.55, 0).

The stereo camera looks at the table from (1.25, 0.55, 0.6) m; the shape estimate comes from it
(``--shape-source parametric``: the paper's fitted parametric ISP; ``camera``: a GP from the
stereo points; ``camera+touch``: that GP updated with every new touch while the hand closes).
The hand closes until every finger's pad pressure passes ``--pressure-threshold``, lifts the
object 10 cm and holds it 2 s.

``--object paper`` runs the box, the can and the ball side by side (one batched episode) and
prints a results table. ``--object PATH`` loads any ``.urdf``/``.obj``/``.stl`` (relative paths
are also looked up in ``pybullet_data``, e.g. ``duck_vhacd.urdf``).

Outputs in ``--out``: ``summary.json`` (per episode: ``success``, ``reason`` (None on
success), ``final_pressure`` (six pads, Pa), ``finger_pressure``, ``contact_count``, ``slip``
(m), ``lift`` (m), ``time_to_contact`` (s), phase ticks and the episode's parameters),
``trajectory.npz`` (joints, phases, pad pressures, f at the fingertips, object position, task
costs per tick), ``frame_*.png`` (camera view at perception, contact, grasp and end of hold),
``plot.png`` (pressures, f at the fingertips and task costs over time) and, for
``camera+explore``, ``estimate_B.png`` per episode ``B``: slices of the estimate after the first
look and after the touches, its zero contour over the posterior standard deviation, the touches
marked (:mod:`torch_gpis.evaluation.explore_plot`).
"""

from __future__ import annotations

import argparse
import json
import warnings
from dataclasses import asdict
from pathlib import Path

from torch_gpis._optional import pyplot, require
from torch_gpis.control.touch_targets import POLICIES as TOUCH_POLICIES
from torch_gpis.errors import InputDataError
from torch_gpis.experiments import _args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``grasp`` options."""
    from torch_gpis.sim.perception import SHAPE_SOURCES

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__
    parser.add_argument(
        "--object", default="box", type=_objects, metavar="{box,cylinder,ball,paper,PATH,...}",
        help="object(s) to grasp, side by side in one batch (default box): box, cylinder, ball, "
        "paper (all three), .urdf/.obj/.stl files (also relative to pybullet_data), folders, "
        "ranges FOLDER:A-B; comma-separated",
    )  # fmt: skip
    parser.add_argument(
        "--position", type=_args.finite, nargs=2, metavar=("X", "Y"), default=(0.55, 0.0),
        help="object centre on the table, metres (default 0.55 0: middle of the region "
        "x in [0.45, 0.65], |y| <= 0.15)",
    )  # fmt: skip
    parser.add_argument("--yaw", type=_args.finite, default=0.0, help="rotation about z (radians)")
    parser.add_argument(
        "--shape-source", choices=SHAPE_SOURCES, default="parametric",
        help="shape estimate driving the controller (default parametric)",
    )  # fmt: skip
    parser.add_argument(
        "--size", type=_args.positive, nargs="+", default=None,
        help="box: x y z; cylinder: radius height; ball: radius (metres); mesh: scale",
    )  # fmt: skip
    parser.add_argument("--mass", type=_args.positive, default=None, help="object mass (kg)")
    parser.add_argument("--friction", type=_args.nonnegative, default=0.8, help="object friction")
    parser.add_argument("--table-height", type=_args.finite, default=0.0, help="table top (m)")
    parser.add_argument("--pressure-threshold", type=_args.positive, default=3000.0,
                        help="per-finger pad pressure that ends the closing (Pa)")  # fmt: skip
    parser.add_argument("--seed", type=_args.nonnegative_int, default=0, help="camera noise seed")
    add_episode_options(parser)
    parser.add_argument("--gui", action="store_true", help="show the (first) scene in a GUI")
    parser.add_argument("--out", type=Path, default=Path("out/grasp"),
                        help="output folder (default out/grasp)")  # fmt: skip
    _args.add_device(parser, EPISODE_DEVICE)


#: What ``--device`` sets for the episodes (grasp, evaluate, demo).
EPISODE_DEVICE = ("episodes (shape estimate, kinematics, controller; cpu or cuda; PyBullet stays "
                  "on the cpu)")  # fmt: skip


def check_device(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """``parser.error`` unless ``--device`` is one the episodes run on (cpu or cuda)."""
    if args.device.type not in ("cpu", "cuda"):
        parser.error(f"argument --device: the episodes run on cpu or cuda, got {args.device}")


def add_episode_options(parser: argparse.ArgumentParser) -> None:
    """The episode options shared with evaluate: attempts, touches, policy, scorer, sites, tips."""
    parser.add_argument(
        "--attempts", type=_args.positive_int, default=None,
        help="grasp attempts: a failed closing or a lost lift opens the hand and regrasps from "
        "the refined estimate, after a lost lift from a fresh look (default 3)",
    )  # fmt: skip
    parser.add_argument(
        "--touches", type=_args.nonnegative_int, default=None,
        help="exploratory touches before the reach (shape source camera+explore; default 4)",
    )  # fmt: skip
    parser.add_argument(
        "--touch-policy", choices=TOUCH_POLICIES, default=None,
        help="camera+explore: touch where the estimate is least sure (variance, the default), "
        "where a touch lowers the variance of the whole estimated surface most (integrated) "
        "or at random reachable points of the estimated surface (the baseline)",
    )  # fmt: skip
    parser.add_argument(
        "--scorer", type=_args.scorer, default=None, metavar="PATH",
        help="learned grasp scorer checkpoint (scripts/train_grasp_scorer.py) as the pre-lift "
        "check: a grasp it scores below its threshold is reopened and regrasped while attempts "
        "are left (GP shape sources only)",
    )  # fmt: skip
    parser.add_argument(
        "--scorer-rejections", type=_args.nonnegative_int, default=None, metavar="N",
        help="with --scorer: the first N closings per episode that the scorer rejects are "
        "regrasped without using an attempt (a rejected grasp never lifted; default 0)",
    )  # fmt: skip
    parser.add_argument(
        "--grasp-site", action=argparse.BooleanOptionalAction, default=None,
        help="aim the fingertips at grasp sites chosen from the estimate: beside a flat object "
        "across its smallest horizontal extent, at mid-height (EpisodeConfig.grasp_site; "
        "default on for camera+touch and camera+explore, off for the other sources)",
    )  # fmt: skip
    parser.add_argument(
        "--tip-variance", action=argparse.BooleanOptionalAction, default=None,
        help="uncertainty-aware tips: the posterior variance at each fingertip scales down "
        "its pull to the estimate (EpisodeConfig.tip_variance; GP sources; default off)",
    )  # fmt: skip


def episode_options(args: argparse.Namespace) -> dict:
    """The given episode options (``--attempts`` ... ``--grasp-site``, ``--tip-variance``)."""
    keys = ("attempts", "touches", "touch_policy", "scorer", "scorer_rejections", "grasp_site",
            "tip_variance")  # fmt: skip
    return {k: getattr(args, k) for k in keys if getattr(args, k) is not None}


def check_scorer(parser: argparse.ArgumentParser, args: argparse.Namespace, sources) -> None:
    """``parser.error`` for ``--scorer`` with parametric (no GP), or rejections without it."""
    if getattr(args, "scorer", None) is not None and "parametric" in sources:
        parser.error("argument --scorer: needs GP shape sources (parametric has no GP)")
    if getattr(args, "scorer_rejections", None) is not None and args.scorer is None:
        parser.error("argument --scorer-rejections: needs --scorer")


def _objects(text: str) -> list[str]:
    from torch_gpis.sim.objects import resolve_objects

    try:
        return resolve_objects(text)
    except InputDataError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def validate(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Checks across options (``parser.error`` on the first bad one)."""
    from torch_gpis.sim.objects import PRIMITIVES
    from torch_gpis.sim.scene import PAPER_OBJECTS, REACHABLE_X, REACHABLE_Y

    if isinstance(args.object, str):  # the default, not yet resolved
        args.object = _objects(args.object)
    _args.check_in(parser, "--position X", args.position[0], REACHABLE_X)
    _args.check_in(parser, "--position Y", args.position[1], REACHABLE_Y)
    if args.size is not None:
        if len(set(args.object)) > 1:
            parser.error("argument --size: takes one object, --object names several")
        kind = args.object[0]
        want = len(PAPER_OBJECTS[kind]["size"]) if kind in PRIMITIVES else 1
        if len(args.size) != want:
            what = f"a {kind}" if kind in PRIMITIVES else "a mesh (its scale)"
            parser.error(f"argument --size: {what} takes {want} number(s), got {len(args.size)}")
    check_device(parser, args)
    check_scorer(parser, args, [args.shape_source])
    _args.check_out(parser, "--out", args.out)


def _plot(out: Path, result, labels: list[str], threshold: float) -> None:
    import numpy as np

    plt = pyplot()

    tr = result.trajectory
    t = tr["time"]
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    for b, lab in enumerate(labels):
        fingers = tr["pressure"][:, b].reshape(len(t), 3, 2).max(-1)
        axes[0].plot(t, fingers.max(-1) / 1000, label=lab)
        axes[1].plot(t, tr["tip_f"][:, b].mean(-1), label=lab)
    axes[0].axhline(threshold / 1000, color="k", ls=":", lw=1)
    axes[0].set_ylabel("largest finger pressure (kPa)")
    axes[1].set_ylabel("mean f at the fingertips")
    for k in sorted(k for k in tr if k.startswith("cost_")):
        with warnings.catch_warnings():  # all-NaN ticks: no episode was reaching
            warnings.simplefilter("ignore", RuntimeWarning)
            c = np.nanmean(tr[k], axis=1)
        axes[2].semilogy(t, np.clip(c, 1e-12, None), label=k[5:])
    axes[2].set_ylabel("task cost (mean over episodes)")
    axes[2].set_xlabel("time (s)")
    axes[0].legend(fontsize=8)
    axes[2].legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(out / "plot.png", dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    """Run the episode(s), write the outputs, print a table; exit code 0 if all succeeded."""
    import numpy as np

    from torch_gpis.sim.episode import EpisodeConfig, run_episodes
    from torch_gpis.sim.scene import ObjectSpec, SceneConfig

    kinds = list(args.object)
    size = tuple(args.size) if args.size else None
    specs = [
        ObjectSpec(
            k,
            position=tuple(args.position),
            yaw=args.yaw,
            size=size,
            mass=args.mass,
            friction=args.friction,
        )  # fmt: skip
        for k in kinds
    ]
    # camera+explore records its arrays for estimate_*.png; the look again after a lost lift
    # stays on as without them (the arrays keep the first look, the pictures need no more)
    explore = args.shape_source == "camera+explore"
    config = EpisodeConfig(
        shape_source=args.shape_source,
        seed=args.seed,
        pressure_threshold=args.pressure_threshold,
        record_frames=True,
        scene=SceneConfig(table_height=args.table_height),
        **({"record_data": True, "relook": True} if explore else {}),
        **episode_options(args),
        device=str(args.device),
    )
    result = run_episodes(specs, config, gui=args.gui)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    episodes = [asdict(o) for o in result.outcomes]
    summary = {
        "success": all(o.success for o in result.outcomes),
        "reason": next((o.reason for o in result.outcomes if o.reason), None),
        "final_pressure": result.outcomes[0].final_pressure,
        "parameters": {
            "object": ",".join(args.object),
            "position": list(args.position),
            "yaw": args.yaw,
            "shape_source": args.shape_source,
            "seed": args.seed,
            "table_height": args.table_height,
            "pressure_threshold": args.pressure_threshold,
            "attempts": config.max_attempts,
            "touches": config.touches,
            "scorer": config.scorer,
            "scorer_rejections": config.scorer_rejections,
            "lift_height": config.lift_height,
            "hold_time": config.hold_time,
            "control_dt": config.control_dt,
            "time_step": config.scene.time_step,
            "solver_iterations": config.scene.solver_iterations,
            "device": config.device,
        },
        "episodes": episodes,
        "wall_time_per_tick": float(np.mean(result.tick_wall)) if result.tick_wall else None,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if result.trajectory:
        np.savez_compressed(out / "trajectory.npz", **result.trajectory)
        _plot(out, result, kinds, args.pressure_threshold)
    Image = require("PIL.Image", extra="viz")
    for i, (label, frame) in enumerate(result.frames):
        Image.fromarray(frame.rgb).save(out / f"frame_{i}_{label}.png")
    if explore and result.data:
        from torch_gpis.evaluation.explore_plot import plot_exploration

        for b, (o, data) in enumerate(zip(result.outcomes, result.data, strict=True)):
            if o.explore is not None and data["cam_points"].shape[0]:
                plot_exploration(data, o.explore, out / f"estimate_{b}.png")
    print(f"{'object':>10} {'success':>8} {'tries':>5} {'lift cm':>8} {'slip mm':>8} "
          f"{'contact s':>9} {'pressures kPa (f1 f2 f3)':>26}  reason")  # fmt: skip
    for o in result.outcomes:
        p = " ".join(f"{v / 1000:6.1f}" for v in o.finger_pressure)
        lift = f"{o.lift * 100:8.1f}" if o.lift is not None else f"{'-':>8}"
        slip = f"{o.slip * 1000:8.1f}" if o.slip is not None else f"{'-':>8}"
        ttc = f"{o.time_to_contact:9.2f}" if o.time_to_contact is not None else f"{'-':>9}"
        print(f"{Path(o.object).name:>10} {str(o.success):>8} {len(o.attempts):>5} {lift} {slip} "
              f"{ttc} {p:>26}  {o.reason or ''}")  # fmt: skip
    print(f"wrote {out / 'summary.json'}")
    return 0 if summary["success"] else 1
