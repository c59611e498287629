"""``torch-gpis reach``: a kinematic reach-and-grasp rollout (no physics) on one object.

World frame: the arm base is at the origin, x points towards the table, z up; the table top is
at ``--table-height`` (default 0, the height of the arm base). The controller starts from the
robot's home posture (palm down about 0.3 m above the table at x = 0.55 m).

Reachable region: object centres with x in [0.40, 0.70] m and |y| <= 0.20 m, standing on the
table (centre height = half the object's height), objects about 5 to 12 cm across; the command
refuses positions outside it (how it was validated: docs/experiments.md).

With ``--batch B`` robot 0 gets the object at ``--position`` and robots 1..B-1 at positions
jittered uniformly by up to ``--spread`` metres in x and y (seeded), all in one batched run.

Outputs in ``--out``: ``summary.json`` (per robot: ``tip_distance`` (true signed distances of
the three fingertips, metres), ``opposition``, ``palm_alignment``, ``joint_limit_violations``,
``min_height_above_table``, ``steps``, ``converged``), ``costs.png`` (task-variable costs over
the steps) and ``posture.png`` (robot 0's final posture).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch

from torch_gpis._optional import pyplot
from torch_gpis.experiments import _args

DEFAULT_SIZE = {"sphere": [0.04], "box": [0.06, 0.05, 0.10], "cylinder": [0.035, 0.12]}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``reach`` options."""
    parser.add_argument("--object", choices=sorted(DEFAULT_SIZE), required=True)
    parser.add_argument(
        "--position", type=_args.finite, nargs=3, metavar=("X", "Y", "Z"), required=True,
        help="object centre in the world frame (metres); x in [0.40, 0.70], |y| <= 0.20, "
        "above the table",
    )  # fmt: skip
    parser.add_argument(
        "--size", type=_args.positive, nargs="+", default=None,
        help="sphere: radius; box: side lengths x y z; cylinder: radius height (metres)",
    )  # fmt: skip
    parser.add_argument("--yaw", type=_args.finite, default=0.0, help="rotation about z (radians)")
    parser.add_argument("--batch", type=_args.positive_int, default=1, help="number of robots B")
    parser.add_argument("--spread", type=_args.nonnegative, default=0.05,
                        help="x/y jitter for robots 1..B-1 (metres)")  # fmt: skip
    parser.add_argument("--steps", type=_args.positive_int, default=300, help="step limit")
    parser.add_argument("--table-height", type=_args.finite, default=0.0)
    parser.add_argument(
        "--potential", choices=["parametric", "gp"], default="parametric",
        help="drive the controller with the shape itself or a GP conditioned on its surface",
    )  # fmt: skip
    parser.add_argument("--points", type=_args.positive_int, default=200,
                        help="GP: surface observations")  # fmt: skip
    parser.add_argument("--length-scale", type=_args.positive, default=0.05,
                        help="GP length scale (m)")  # fmt: skip
    parser.add_argument("--seed", type=_args.nonnegative_int, default=0)
    parser.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    parser.add_argument("--out", type=Path, required=True)
    _args.add_device(parser, "robot, shape and controller")


#: Validated region of object centres (x range, y range), metres.
REACH_X = (0.40, 0.70)
REACH_Y = (-0.20, 0.20)


def validate(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Checks across options (``parser.error`` on the first bad one)."""
    x, y, z = args.position
    jitter = args.spread if args.batch > 1 else 0.0
    _args.check_in(parser, "--position X", x, (REACH_X[0] + jitter, REACH_X[1] - jitter))
    _args.check_in(parser, "--position Y", y, (REACH_Y[0] + jitter, REACH_Y[1] - jitter))
    if not z > args.table_height:
        parser.error(f"argument --position Z: {z:g} is not above the table ({args.table_height:g})")
    if args.size is not None and len(args.size) != len(DEFAULT_SIZE[args.object]):
        parser.error(
            f"argument --size: a {args.object} takes {len(DEFAULT_SIZE[args.object])} "
            f"number(s), got {len(args.size)}"
        )
    _args.check_out(parser, "--out", args.out)


def make_shape(kind: str, centre: torch.Tensor, size: list[float], yaw: float):
    """The parametric shape batch for centres `(B, 3)`."""
    from torch_gpis.shapes import Box, Cylinder, Sphere

    n = centre.shape[0]
    expected = len(DEFAULT_SIZE[kind])
    if len(size) != expected:
        raise ValueError(f"`--size` for a {kind} takes {expected} number(s), got {size}")
    if any(not (s > 0 and math.isfinite(s)) for s in size):
        raise ValueError(f"`--size` must be positive, got {size}")
    yaw_t = torch.full((n,), yaw, dtype=centre.dtype, device=centre.device)
    if kind == "sphere":
        return Sphere(centre, size[0])
    if kind == "box":
        half = 0.5 * torch.tensor(size, dtype=centre.dtype, device=centre.device).expand(n, 3)
        return Box(centre, half, yaw=yaw_t)
    return Cylinder(centre, size[0], 0.5 * size[1], yaw=yaw_t)


def gp_potential(shape, n_points: int, length_scale: float, seed: int):
    """A GP posterior conditioned on points and normals sampled from ``shape``'s surface.

    Normal noise is large (0.3 times the squared slope) on purpose: sampled normals jump at a
    box's edges and a stiff fit to them makes the posterior ring far from the object. The
    posterior still rounds edges and rims by up to ~5 mm (200 points, length scale 5 cm), and
    the fingertips settle on the *posterior's* surface, so on boxes near the edges of the
    reachable region a fingertip can end a few millimetres off the true surface.
    Returns the posterior and the observed points' centroid (the controller's approach point
    where the posterior has fallen back to its prior mean).
    """
    from torch_gpis.gp.gpis import GPIS
    from torch_gpis.gp.kernels import SquaredExponential

    gen = torch.Generator(device=shape.center.device).manual_seed(seed)
    points, normals = shape.sample_surface(n_points, generator=gen)
    slope = 3.0
    gp = GPIS(SquaredExponential(length_scale=length_scale, variance=1.0), prior_mean=1.0)
    post = gp.condition(
        points, normals=normals, point_noise=1e-4, normal_noise=0.3 * slope**2,
        normal_scale=slope,
    )  # fmt: skip
    return post, points.mean(-2)


def _plots(out: Path, traj, robot, shape, q, table_height: float) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, c in traj.costs.items():
        ax.semilogy(c.mean(-1).clamp_min(1e-12).cpu().numpy(), label=name)
    ax.set_xlabel("step")
    ax.set_ylabel("weighted cost (mean over robots)")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "costs.png", dpi=120)
    plt.close(fig)

    fig = plt.figure(figsize=(6, 6))
    ax = fig.add_subplot(projection="3d")
    seg = robot.skeleton(q[:1])[0].cpu().numpy()
    for s in seg:
        ax.plot(s[:, 0], s[:, 1], s[:, 2], color="tab:blue", lw=2)
    pts, _ = shape.sample_surface(
        600, generator=torch.Generator(shape.center.device).manual_seed(1)
    )
    p = pts.reshape(-1, *pts.shape[-2:])[0].cpu().numpy()
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=2, color="tab:orange", alpha=0.5)
    from torch_gpis.control.robot import TIPS

    tips = robot.forward(q[:1], jacobian=False).pos[0, robot.index(*TIPS)].cpu().numpy()
    ax.scatter(tips[:, 0], tips[:, 1], tips[:, 2], s=25, color="k")
    c = p.mean(0)
    half = 0.25
    xx, yy = torch.meshgrid(
        torch.linspace(c[0] - half, c[0] + half, 2), torch.linspace(c[1] - half, c[1] + half, 2),
        indexing="ij",
    )  # fmt: skip
    ax.plot_surface(xx.numpy(), yy.numpy(), 0 * xx.numpy() + table_height, alpha=0.15, color="grey")
    ax.set_xlim(c[0] - half, c[0] + half)
    ax.set_ylim(c[1] - half, c[1] + half)
    ax.set_zlim(table_height, table_height + 2 * half)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    ax.set_title("final posture (robot 0)")
    fig.savefig(out / "posture.png", dpi=120)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    """Run the rollout and write the summary and figures; returns the exit code."""
    from torch_gpis.control import ControllerConfig, ReachGraspController
    from torch_gpis.control.robot import Robot
    from torch_gpis.control.rollout import grasp_metrics, rollout

    dtype = getattr(torch, args.dtype)
    size = args.size if args.size is not None else DEFAULT_SIZE[args.object]
    gen = torch.Generator().manual_seed(args.seed)
    centre = torch.tensor(args.position, dtype=torch.float64).expand(args.batch, 3).clone()
    jitter = (2 * torch.rand(args.batch, 2, generator=gen, dtype=torch.float64) - 1) * args.spread
    jitter[0] = 0.0
    centre[:, :2] += jitter
    centre = centre.to(device=args.device, dtype=dtype)  # the jitter is drawn on the cpu
    shape = make_shape(args.object, centre, size, args.yaw)
    approach = None
    if args.potential == "gp":
        potential, approach = gp_potential(shape, args.points, args.length_scale, args.seed)
    else:
        potential = shape

    robot = Robot()
    controller = ReachGraspController(robot, ControllerConfig(table_height=args.table_height))
    traj = rollout(
        controller, potential, robot.home(args.batch, like=centre), steps=args.steps,
        approach=approach,
    )  # fmt: skip
    q = traj.final
    m = grasp_metrics(robot, shape, q, args.table_height)
    robots = []
    for b in range(args.batch):
        robots.append(
            {
                "object_position": centre[b].tolist(),
                "tip_distance": m["tip_distance"][b].tolist(),
                "opposition": float(m["opposition"][b]),
                "palm_alignment": float(m["palm_alignment"][b]),
                "joint_limit_violations": int(m["joint_limit_violations"][b]),
                "min_height_above_table": float(m["min_height_above_table"][b]),
                "steps": int(traj.steps[b]),
                "converged": bool(traj.converged[b]),
            }
        )
    args.out.mkdir(parents=True, exist_ok=True)
    summary = {
        "object": args.object,
        "size": size,
        "yaw": args.yaw,
        "potential": args.potential,
        "table_height": args.table_height,
        "robots": robots,
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    _plots(args.out, traj, robot, shape, q, args.table_height)
    ok = sum(r["converged"] for r in robots)
    worst = max(abs(d) for r in robots for d in r["tip_distance"])
    print(f"{ok}/{args.batch} converged; worst fingertip distance {worst * 1000:.1f} mm")
    print(f"wrote {args.out / 'summary.json'}")
    return 0
