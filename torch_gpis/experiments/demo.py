"""``torch-gpis demo``: the headless main demo.

Estimates the paper's three objects (a box, a can and a ball, hand-sized, in metres) from a
few noisy surface points and touches, batched in one GP, and reports how well the estimate
matches the truth. Writes ``summary.json``, ``shapes.png`` (slices of the estimated potential,
its uncertainty and the true outline) and one ``estimate_<object>.ply`` mesh per object to
``--out``; prints a results table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from torch_gpis.gp import GPIS
from torch_gpis.kernels import SquaredExponential
from torch_gpis.metrics import grid_points, inside, iou_from_inside, similarity_from_inside
from torch_gpis.shapes import Box, Cylinder, Sphere

OBJECTS = ("box", "can", "ball")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``torch-gpis demo``."""
    parser.add_argument("--out", type=Path, default=Path("results/demo"), help="output folder")
    parser.add_argument("--points", type=int, default=60, help="surface points per object")
    parser.add_argument("--touches", type=int, default=6, help="touches (point+normal) per object")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--resolution", type=int, default=48, help="grid cells per axis")


def make_objects(dtype=torch.float64):
    """The paper's objects standing on a table at z = 0, 0.5 m in front of the arm."""
    c = torch.tensor([[0.5, 0.15, 0.06], [0.5, 0.0, 0.06], [0.5, -0.15, 0.04]], dtype=dtype)
    return c, [
        Box(c[0], torch.tensor([0.03, 0.04, 0.06], dtype=dtype), yaw=0.3),
        Cylinder(c[1], 0.035, 0.06),
        Sphere(c[2], 0.04),
    ]


def observe(objects, n_points: int, n_touch: int, gen: torch.Generator):
    """Noisy points seen from the camera side (x < object) plus precise touches with normals."""
    camera = torch.tensor([0.0, 0.0, 0.6], dtype=torch.float64)
    pts, nrm, nnoise, noise = [], [], [], []
    for obj in objects:
        p, n = obj.sample_surface(8 * n_points, generator=gen)
        ray = p - camera
        ray = ray / ray.norm(dim=-1, keepdim=True)
        seen = (n * ray).sum(-1) < -0.2  # surfaces facing the camera
        p, ray = p[seen][:n_points], ray[seen][:n_points]
        p = p + 0.002 * torch.randn(p.shape, generator=gen, dtype=p.dtype)  # ~2 mm stereo noise
        tp, tn = obj.sample_surface(n_touch, generator=gen)
        pts.append(torch.cat([p, tp]))
        # a camera point's normal is only known to face the camera: the reversed viewing ray,
        # with a large variance; touches give precise normals
        nrm.append(torch.cat([-ray, tn]))
        nnoise.append(torch.cat([torch.full((len(p),), 0.3), torch.full((n_touch,), 1e-3)]))
        noise.append(torch.cat([torch.full((len(p),), 4e-6), torch.full((n_touch,), 1e-8)]))
    return (
        torch.stack(pts),
        torch.stack(nrm),
        torch.stack(nnoise).double(),
        torch.stack(noise).double(),
    )


def run(args: argparse.Namespace) -> int:
    """Run the demo; returns the process exit code."""
    t0 = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    gen = torch.Generator().manual_seed(args.seed)
    centers, objects = make_objects()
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
    summary = {"objects": {}, "settings": vars(args) | {"out": str(out)}}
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
    print(
        f"{'object':8} {'similarity (bias)':>18} {'similarity (shaped)':>20} {'IoU (shaped)':>13}"
    )
    for name, r in summary["objects"].items():
        print(
            f"{name:8} {r['constant bias']['similarity']:18.3f} "
            f"{r['shaped prior mean']['similarity']:20.3f} {r['shaped prior mean']['iou']:13.3f}"
        )
    print(f"wrote {out}/summary.json, shapes.png and meshes in {summary['seconds']:.1f} s")
    return 0


def _figure(path, objects, centers, post, x, has_n) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(12, 7.5), constrained_layout=True)
    g = torch.linspace(-0.09, 0.09, 121, dtype=torch.float64)
    gx, gy = torch.meshgrid(g, g, indexing="ij")
    for i, obj in enumerate(objects):
        plane = torch.stack(
            [gx + centers[i, 0], gy + centers[i, 1], torch.full_like(gx, float(centers[i, 2]))], -1
        )
        q = plane.reshape(1, -1, 3).expand(len(objects), -1, 3)
        f, v = post.mean_and_variance(q)
        f, v = f[i].reshape(gx.shape), v[i].reshape(gx.shape)
        sd = obj.signed_distance(plane.reshape(-1, 3)).reshape(gx.shape)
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
            near = (x[i, :, 2] - centers[i, 2]).abs() < 0.01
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
    from torch_gpis.mesh import marching_cubes, save_mesh

    meshes = marching_cubes(post, centers - 0.09, centers + 0.09, resolution=40)
    for name, mesh in zip(OBJECTS, meshes, strict=True):
        if mesh is not None:
            save_mesh(mesh, out / f"estimate_{name}.ply")
