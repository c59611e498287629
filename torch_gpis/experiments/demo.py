"""``torch-gpis demo``: the headless main demo.

1. Grasping (PyBullet, headless): the paper's box, can and ball, each seen by the simulated
   stereo camera, grasped until the pad pressure passes the threshold, lifted 10 cm and held
   2 s, once with the paper's parametric shape fitted to the camera points and once with the
   GP estimate from the camera updated online by touch. Outputs of ``torch-gpis grasp`` in
   ``grasp_parametric/`` and ``grasp_camera_touch/`` (summary, trajectory, frames, plots).
2. Shape estimation: the same objects estimated from a few surface points with normals
   (touches), batched in one GP, with a constant bias and with a shaped prior mean; similarity
   to the truth, ``shapes.png`` (slices of the estimate, its uncertainty and the true outline)
   and ``estimate_<object>.ply`` meshes in ``shapes/``.

``summary.json`` in ``--out`` collects both; a results table is printed.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from torch_gpis._optional import pyplot
from torch_gpis.experiments import _args
from torch_gpis.geometry import grid_points, inside, iou_from_inside, similarity_from_inside
from torch_gpis.gp.gpis import GPIS
from torch_gpis.gp.kernels import SquaredExponential
from torch_gpis.shapes import Box, Cylinder, Sphere

OBJECTS = ("box", "can", "ball")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``torch-gpis demo``."""
    parser.add_argument("--out", type=Path, default=Path("results/demo"), help="output folder")
    parser.add_argument("--points", type=_args.nonnegative_int, default=0,
                        help="camera points per object")  # fmt: skip
    parser.add_argument("--touches", type=_args.positive_int, default=40,
                        help="touches (point+normal) per object")  # fmt: skip
    parser.add_argument("--seed", type=_args.nonnegative_int, default=0)
    parser.add_argument("--attempts", type=_args.positive_int, default=None,
                        help="grasp attempts (regrasps) per episode (default 3)")  # fmt: skip
    parser.add_argument("--explore-touches", type=_args.nonnegative_int, default=0,
                        help="also grasp with camera+explore after this many touches "
                        "(default 0: not)")  # fmt: skip
    parser.add_argument("--resolution", type=_resolution, default=48,
                        help="grid cells per axis (>= 4)")  # fmt: skip
    parser.add_argument("--skip-grasp", action="store_true", help="only the shape estimation")
    _args.add_device(parser, "shape estimation and the grasp episodes (PyBullet stays on the cpu)")


def _resolution(text: str) -> int:
    return _args.integer(text, 4)


def validate(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Checks across options."""
    if not args.skip_grasp:
        from torch_gpis.experiments.grasp import check_device

        check_device(parser, args)
    _args.check_out(parser, "--out", args.out)


def make_objects(dtype=torch.float64, device=None):
    """The paper's objects standing on a table at z = 0, 0.5 m in front of the arm."""
    opts = {"dtype": dtype, "device": device}
    c = torch.tensor([[0.5, 0.15, 0.06], [0.5, 0.0, 0.06], [0.5, -0.15, 0.04]], **opts)
    return c, [
        Box(c[0], torch.tensor([0.03, 0.04, 0.06], **opts), yaw=0.3),
        Cylinder(c[1], 0.035, 0.06),
        Sphere(c[2], 0.04),
    ]


def observe(objects, n_points: int, n_touch: int, gen: torch.Generator):
    """Noisy points seen from the camera side (x < object) plus precise touches with normals."""
    pts, nrm, nnoise, noise = [], [], [], []
    for obj in objects:
        p, n = obj.sample_surface(8 * max(n_points, 1), generator=gen)
        opts = {"dtype": p.dtype, "device": p.device}
        camera = torch.tensor([0.0, 0.0, 0.6], **opts)
        ray = p - camera
        ray = ray / ray.norm(dim=-1, keepdim=True)
        seen = (n * ray).sum(-1) < -0.2  # surfaces facing the camera
        p, ray = p[seen][:n_points], ray[seen][:n_points]  # n_points = 0: touches only
        p = p + 0.002 * torch.randn(p.shape, generator=gen, **opts)  # ~2 mm stereo noise
        tp, tn = obj.sample_surface(n_touch, generator=gen)
        pts.append(torch.cat([p, tp]))
        # a camera point's normal is only known to face the camera: the reversed viewing ray,
        # with a large variance; touches give precise normals
        nrm.append(torch.cat([-ray, tn]))
        nnoise.append(
            torch.cat([torch.full((len(p),), 0.3, **opts), torch.full((n_touch,), 1e-3, **opts)])
        )
        noise.append(
            torch.cat([torch.full((len(p),), 4e-6, **opts), torch.full((n_touch,), 1e-8, **opts)])
        )
    return (
        torch.stack(pts),
        torch.stack(nrm),
        torch.stack(nnoise).double(),
        torch.stack(noise).double(),
    )


GRASP_SOURCES = ("parametric", "camera+touch")


def grasp_part(
    out: Path, seed: int, attempts: int | None = None, touches: int = 0, device: str = "cpu"
) -> dict:
    """Run ``torch-gpis grasp --object paper`` for each shape source; their summaries.

    ``touches > 0`` adds ``camera+explore`` with that many touches; ``attempts`` and ``device``
    are passed on.
    """
    from torch_gpis.experiments import grasp

    results = {}
    sources = GRASP_SOURCES + (("camera+explore",) if touches > 0 else ())
    for src in sources:
        parser = argparse.ArgumentParser()
        grasp.add_arguments(parser)
        folder = out / f"grasp_{src.replace('+', '_')}"
        extra = ["--device", device]
        if attempts is not None:
            extra += ["--attempts", str(attempts)]
        if src == "camera+explore":
            extra += ["--touches", str(touches)]
        gargs = parser.parse_args(
            ["--object", "paper", "--shape-source", src, "--seed", str(seed), "--out", str(folder)]
            + extra
        )
        print(f"== grasping the paper's objects, shape source: {src}")
        grasp.run(gargs)  # its exit code says whether all succeeded; the demo goes on
        results[src] = json.loads((folder / "summary.json").read_text())
    return results


def run(args: argparse.Namespace) -> int:
    """Run the demo; returns the process exit code."""
    t0 = time.perf_counter()
    root = Path(args.out)
    root.mkdir(parents=True, exist_ok=True)
    grasps = (
        {}
        if args.skip_grasp
        else grasp_part(root, args.seed, args.attempts, args.explore_touches, str(args.device))
    )
    out = root / "shapes"
    out.mkdir(parents=True, exist_ok=True)
    print("== shape estimation from touches")
    gen = torch.Generator(device=args.device).manual_seed(args.seed)
    centers, objects = make_objects(device=args.device)
    x, n, normal_noise, noise = observe(objects, args.points, args.touches, gen)
    touched = normal_noise < 0.01
    # hyperparameters from the objects' size (metres): length scale ~ half the object's
    # radius, slope of f at the surface 1 / length scale so f reaches the bias about a
    # length scale away
    size = (x - x.mean(-2, keepdim=True)).norm(dim=-1).mean(-1)  # (B,)
    ls = 0.5 * size
    kernel = SquaredExponential(length_scale=ls, variance=1.0)
    kw = dict(point_noise=noise, normal_noise=normal_noise, normal_scale=1.0 / ls)
    c = x.mean(-2)
    crude = Sphere(c, radius=size, decay=float(ls.mean()))  # a prior mean shaped by the data
    estimates = {
        "constant bias": GPIS(kernel, 1.0).condition(x, n, **kw),
        "shaped prior mean": GPIS(kernel, crude).condition(x, n, **kw),
    }
    grid, res, _ = grid_points(centers - 0.09, centers + 0.09, args.resolution)
    truth = torch.stack([inside(o, grid[i]) for i, o in enumerate(objects)])
    settings = vars(args) | {"out": str(out), "device": str(args.device)}
    summary = {"objects": {}, "settings": settings}
    for i, name in enumerate(OBJECTS):
        summary["objects"][name] = {"length_scale_m": float(ls[i]), "observations": int(x.shape[1])}
    for label, post in estimates.items():
        est = inside(post, grid)
        sim = similarity_from_inside(est, truth, torch.float64)
        iou = iou_from_inside(est, truth, torch.float64)
        for i, name in enumerate(OBJECTS):
            summary["objects"][name][label] = {"similarity": float(sim[i]), "iou": float(iou[i])}
    post = estimates["shaped prior mean"]
    _figure(out / "shapes.png", objects, centers, post, x, touched)
    _meshes(out, post, centers)
    summary["seconds"] = time.perf_counter() - t0
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    total = {"shape_estimation": summary, "grasp": grasps, "seconds": summary["seconds"]}
    (root / "summary.json").write_text(json.dumps(total, indent=2))
    print(
        f"{'object':8} {'similarity (bias)':>18} {'similarity (shaped)':>20} {'IoU (shaped)':>13}"
    )
    for name, r in summary["objects"].items():
        print(
            f"{name:8} {r['constant bias']['similarity']:18.3f} "
            f"{r['shaped prior mean']['similarity']:20.3f} {r['shaped prior mean']['iou']:13.3f}"
        )
    if grasps:
        print(f"\n{'grasp':8} " + " ".join(f"{s:>14}" for s in GRASP_SOURCES))
        for i, name in enumerate(("box", "can", "ball")):
            cells = []
            for src in GRASP_SOURCES:
                ep = grasps[src]["episodes"][i]
                cells.append(f"{'lifted' if ep['success'] else 'failed':>14}")
            print(f"{name:8} " + " ".join(cells))
    print(f"wrote {root}/summary.json and pictures in {summary['seconds']:.1f} s")
    return 0


def _figure(path, objects, centers, post, x, has_n) -> None:
    x, has_n = x.cpu(), has_n.cpu()  # matplotlib reads host memory
    plt = pyplot()
    fig, axes = plt.subplots(2, 3, figsize=(12, 7.5), constrained_layout=True)
    g = torch.linspace(-0.09, 0.09, 121, dtype=torch.float64, device=centers.device)
    gxd, gyd = torch.meshgrid(g, g, indexing="ij")
    gx, gy = gxd.cpu(), gyd.cpu()
    for i, obj in enumerate(objects):
        plane = torch.stack(
            [gxd + centers[i, 0], gyd + centers[i, 1], torch.full_like(gxd, float(centers[i, 2]))],
            -1,
        )
        q = plane.reshape(1, -1, 3).expand(len(objects), -1, 3)
        f, v = post.mean_and_variance(q)
        f, v = f[i].reshape(gx.shape).cpu(), v[i].reshape(gx.shape).cpu()
        sd = obj.signed_distance(plane.reshape(-1, 3)).reshape(gx.shape).cpu()
        ext = [
            float(gx.min() + centers[i, 0]),
            float(gx.max() + centers[i, 0]),
            float(gy.min() + centers[i, 1]),
            float(gy.max() + centers[i, 1]),
        ]
        for row, (img, title, cmap) in enumerate(
            ((f, "posterior mean f", "RdBu"), (v.sqrt(), "posterior std", "viridis"))
        ):
            ax = axes[row, i]
            im = ax.imshow(
                img.T.numpy(),
                origin="lower",
                extent=ext,
                cmap=cmap,
                vmin=(-1 if row == 0 else None),
                vmax=(1 if row == 0 else None),
            )
            ax.contour(
                gx.numpy() + float(centers[i, 0]),
                gy.numpy() + float(centers[i, 1]),
                f.numpy(),
                [0],
                colors="k",
            )
            ax.contour(
                gx.numpy() + float(centers[i, 0]),
                gy.numpy() + float(centers[i, 1]),
                sd.numpy(),
                [0],
                colors="lime",
                linestyles="--",
            )
            near = (x[i, :, 2] - float(centers[i, 2])).abs() < 0.01
            ax.scatter(
                x[i, near & ~has_n[i], 0], x[i, near & ~has_n[i], 1], s=6, c="k", label="camera"
            )
            ax.scatter(
                x[i, near & has_n[i], 0],
                x[i, near & has_n[i], 1],
                s=20,
                c="m",
                marker="^",
                label="touch",
            )
            ax.set_title(f"{OBJECTS[i]}: {title} (z = {float(centers[i, 2]):.2f} m)")
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]")
            fig.colorbar(im, ax=ax, shrink=0.8)
    axes[0, 0].legend(loc="lower left", fontsize=7)
    fig.suptitle("GP shape estimates (black: f = 0, green dashed: true surface)")
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _meshes(out: Path, post, centers) -> None:
    from torch_gpis.geometry.mesh import marching_cubes, save_mesh

    meshes = marching_cubes(post, centers - 0.09, centers + 0.09, resolution=40)
    for name, mesh in zip(OBJECTS, meshes, strict=True):
        if mesh is not None:
            save_mesh(mesh, out / f"estimate_{name}.ply")
