"""fit_shape on pybullet_data meshes: similarity and time per remedy and number of points.

Usage: python scripts/bench_estimate.py [--meshes bunny duck] [--counts 50 100 200] [--size 0.1]
           [--device cpu|cuda]
       python scripts/bench_estimate.py --update [--device cuda]  (update vs condition per count)
Prints the device, then one row per (mesh, count, remedy): similarity, IoU and seconds (fit +
condition), the median over --repeats random point draws (batched: all draws are one batch).
The draws are made on the CPU (the same points on every device) and moved to --device, where
the fit, the grid and the inside tests run.
"""

from __future__ import annotations

import argparse
import time

import torch

from torch_gpis.experiments._args import device as device_arg
from torch_gpis.geometry import grid_points, inside, iou_from_inside, similarity_from_inside
from torch_gpis.geometry.mesh import load_pybullet_mesh, sample_mesh_surface
from torch_gpis.gp.estimator import REMEDIES, estimate_shape


def sync(device: torch.device) -> None:
    """Wait for ``device``'s queued kernels, so that a wall clock reads their time."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--meshes", nargs="+", default=["bunny", "duck"])
    ap.add_argument("--counts", nargs="+", type=int, default=[50, 100, 200])
    ap.add_argument("--remedies", nargs="+", default=list(REMEDIES))
    ap.add_argument("--size", type=float, default=0.1)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--resolution", type=int, default=48)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--update", action="store_true", help="only time update vs condition")
    ap.add_argument("--device", type=device_arg, default=torch.device("cpu"), help="default cpu")
    args = ap.parse_args()
    dev = args.device
    if args.update:
        update_vs_condition(objects=args.repeats, device=dev)
        return
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    print(f"device {dev}, float64, 1 thread")
    print(f"{'mesh':6} {'N':>4} {'remedy':10} {'similarity':>10} {'IoU':>6} {'seconds':>8}")
    for name in args.meshes:
        mesh = load_pybullet_mesh(name, size=args.size)
        half = 0.6 * args.size
        grid, _, _ = grid_points(-half, half, args.resolution, dim=3, device=dev)
        truth = inside(mesh, grid)
        for n in args.counts:
            gen = torch.Generator().manual_seed(args.seed + n)
            pts, nrm = sample_mesh_surface([mesh] * args.repeats, n, generator=gen)
            pts, nrm = pts.to(dev), nrm.to(dev)
            for remedy in args.remedies:
                sync(dev)
                t0 = time.perf_counter()
                fit = estimate_shape(pts, nrm, remedy=remedy)
                sync(dev)
                dt = (time.perf_counter() - t0) / args.repeats
                est = inside(fit.posterior, grid)
                sim = similarity_from_inside(est, truth).median()
                iou = iou_from_inside(est, truth).median()
                print(
                    f"{name:6} {n:4d} {remedy:10} {float(sim):10.3f} {float(iou):6.3f} "
                    f"{dt:8.2f}   l={fit.length_scale.median():.4f} "
                    f"c={fit.normal_scale.median():.1f} ps={fit.point_std.median():.2e} "
                    f"ns={fit.normal_std.median():.3f} s2={fit.variance.median():.2f}",
                    flush=True,
                )


def update_vs_condition(
    objects: int = 300, counts: int = 30, dim: int = 2, device: torch.device | None = None
) -> None:
    """Time the per-count loop: Posterior.update by one touch vs condition from scratch.

    The shapes and their surface points are drawn on the CPU and moved to ``device``.
    """
    from torch_gpis.geometry.mesh import sample_potential_surface
    from torch_gpis.gp.estimator import mean_slope
    from torch_gpis.gp.gpis import GPIS
    from torch_gpis.gp.kernels import SquaredExponential
    from torch_gpis.shapes import RandomShape

    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(0)
    shapes = RandomShape(objects, dim, 0.3, num_features=256, generator=gen, dtype=torch.float64)
    p, n = sample_potential_surface(
        shapes, counts, -1.0, 1.0, resolution=96, dim=dim, generator=gen
    )
    q = torch.rand(objects, 50, dim, generator=gen, dtype=torch.float64) * 2 - 1
    device = torch.device("cpu") if device is None else device
    p, n, q = p.to(device), n.to(device), q.to(device)
    c = mean_slope(dim) / 0.3
    gp = GPIS(SquaredExponential(length_scale=0.3), 1.0)
    kw = {"point_noise": 1e-4, "normal_noise": 1e-2, "normal_scale": c}
    sync(device)
    t0 = time.perf_counter()
    post = gp.condition(p[:, :1], n[:, :1], **kw)
    for k in range(2, counts + 1):
        post = post.update(p[:, k - 1 : k], n[:, k - 1 : k], **kw)
    sync(device)
    t_update = time.perf_counter() - t0
    t0 = time.perf_counter()
    for k in range(1, counts + 1):
        ref = gp.condition(p[:, :k], n[:, :k], **kw)
    sync(device)
    t_condition = time.perf_counter() - t0
    err = float((post.mean(q) - ref.mean(q)).abs().max())
    print(
        f"device {device}: {objects} objects, {counts} counts, {dim}-D: update {t_update:.2f} s, "
        f"condition {t_condition:.2f} s, ratio {t_condition / t_update:.1f}, max diff {err:.1e}"
    )


if __name__ == "__main__":
    main()
