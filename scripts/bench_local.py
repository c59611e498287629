"""Benchmark LocalGPIS against the dense GPIS; prints accuracy, times and peak memory in one run.

1. Accuracy and speed at N = 3000 points with normals, against the dense posterior: queries
   within two length scales of the surface (surface point + offset along the normal, uniform in
   [-2, 2] l); the largest value difference, the 99th percentile of the relative gradient
   difference ``|g_local - g_dense| / |g_dense|`` and the time of condition + ``mean_and_grad``.
   Shapes: the ellipsoid with semi-axes 6, 5, 4 l (the set the defaults were chosen on) and
   held-out random tori (radii and orientation drawn from ``--seeds``, never used for tuning).
   One more row runs the ellipsoid with a local coarse level (``coarse_dense_max`` = 300), the
   chain that larger N uses, so that its accuracy is measured too.
2. Scaling with the default cells: condition + ``mean_and_grad`` at N = 10 000 (100 000
   queries) and N = 100 000 (1 000 000 queries). The ellipsoid grows with sqrt(N) so the surface
   density stays that of case 1 (a larger scene, not a denser scan).

Every case runs in a fresh process, float64, one thread; the scaling rows print the wall time
and the process's CPU time (on a shared machine the wall time also counts waiting for a core).
Peak memory is that process's maximum resident set (``resource.getrusage``) minus its resident
set before the case (on CUDA: the peak allocated GPU memory).

Usage: python scripts/bench_local.py [--device cpu|cuda] [--sizes 10000 100000] [--seeds 1 2]
    [--skip-accuracy] [--skip-scaling]
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import resource
import time

import torch

from torch_gpis import GPIS, SquaredExponential
from torch_gpis.gp.local import LocalGPIS, LocalPosterior

AXES = (6.0, 5.0, 4.0)  # semi-axes of the N = 3000 ellipsoid, in length scales
N_ACC = 3000
M_ACC = 20000
KERNEL = SquaredExponential(length_scale=1.0, variance=1.0)


def fibonacci_sphere(n: int) -> torch.Tensor:
    i = torch.arange(n, dtype=torch.float64) + 0.5
    phi = torch.acos(1 - 2 * i / n)
    theta = math.pi * (1 + 5**0.5) * i
    return torch.stack(
        [torch.cos(theta) * torch.sin(phi), torch.sin(theta) * torch.sin(phi), torch.cos(phi)], -1
    )


def ellipsoid(N: int, M: int, scale: float = 1.0, seed: int = 1):
    """N points and normals on the ellipsoid ``scale * AXES``; M queries within 2 l of it."""
    a = scale * torch.tensor(AXES, dtype=torch.float64)
    u = fibonacci_sphere(N)
    n = u / a
    g = torch.Generator().manual_seed(seed)
    uq = torch.randn(M, 3, generator=g, dtype=torch.float64)
    uq = uq / uq.norm(dim=-1, keepdim=True)
    nq = uq / a
    nq = nq / nq.norm(dim=-1, keepdim=True)
    t = 4.0 * torch.rand(M, 1, generator=g, dtype=torch.float64) - 2.0
    return u * a, n / n.norm(dim=-1, keepdim=True), uq * a + t * nq, t.squeeze(-1)


def torus(N: int, M: int, seed: int):
    """A random torus (R in [4.5, 5.5] l, r in [2.2, 2.8] l, random rotation): N area-uniform
    points with normals, M queries within 2 l of the surface (offset along the normal)."""
    g = torch.Generator().manual_seed(1000 + seed)
    R = 4.5 + torch.rand((), generator=g, dtype=torch.float64)
    r = 2.2 + 0.6 * torch.rand((), generator=g, dtype=torch.float64)
    rot, _ = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))

    def sample(k):
        u = 2 * math.pi * torch.rand(4 * k, generator=g, dtype=torch.float64)
        v = 2 * math.pi * torch.rand(4 * k, generator=g, dtype=torch.float64)
        ok = torch.rand(4 * k, generator=g, dtype=torch.float64) * (R + r) < R + r * v.cos()
        u, v = u[ok][:k], v[ok][:k]
        n = torch.stack([v.cos() * u.cos(), v.cos() * u.sin(), v.sin()], -1)
        c = torch.stack([u.cos(), u.sin(), torch.zeros_like(u)], -1) * R
        return (c + r * n) @ rot.T, n @ rot.T

    x, n = sample(N)
    xs, ns = sample(M)
    t = 4.0 * torch.rand(M, 1, generator=g, dtype=torch.float64) - 2.0
    return x, n, xs + t * ns, t.squeeze(-1)


def case(kind: str, shape: str, N: int, M: int, device: str, params: dict, want_values: bool):
    torch.set_num_threads(1)
    if shape == "ellipsoid":
        x, n, xq, _ = ellipsoid(N, M, math.sqrt(N / N_ACC))
    else:
        x, n, xq, _ = torus(N, M, int(shape.split(":")[1]))
    x, n, xq = x.to(device), n.to(device), xq.to(device)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    cuda = device.startswith("cuda")
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t, c0 = time.perf_counter(), time.process_time()
    gp = GPIS(KERNEL) if kind == "dense" else LocalGPIS(KERNEL, **params)
    post = gp.condition(x, n, point_noise=1e-4, normal_noise=1e-3)
    f, g = post.mean_and_grad(xq)  # local experts are conditioned here, on first use
    if cuda:
        torch.cuda.synchronize()
    total, cpu = time.perf_counter() - t, time.process_time() - c0
    peak = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 2**20  # KiB -> GiB
    if cuda:
        peak = torch.cuda.max_memory_allocated() / 2**30
    out = {"total": total, "cpu": cpu, "peak": peak}
    if kind == "local":
        counts = post.cell_counts.double()
        levels, c = 1, post.coarse
        while c is not None and isinstance(c, LocalPosterior):
            levels, c = levels + 1, c.coarse
        out.update(
            cells=post.num_cells, nmean=float(counts.mean()), levels=levels + (c is not None)
        )
    if want_values:
        out.update(f=f.cpu(), g=g.cpu())
    return out


def run(*args):
    with mp.get_context("spawn").Pool(1) as pool:
        return pool.apply(case, args)


def accuracy(args, unit: str) -> None:
    print(f"\n1. N = {N_ACC} with normals, {M_ACC} queries within 2 l of the surface")
    print(
        f"  {'shape':>12} {'model':>14} {'levels':>6} {'cells':>6} {'n/cell':>6} {'time s':>7} "
        f"{'peak':>12} {'max|df|':>8} {'p99 rel dg':>10} {'dense/local':>11}"
    )
    rows = [("ellipsoid", {}, "defaults"), ("ellipsoid", {"coarse_dense_max": 300}, "local coarse")]
    rows += [(f"torus:{s}", {}, "defaults") for s in args.seeds]
    dense = {}
    for shape, p, name in rows:
        if shape not in dense:
            dense[shape] = run("dense", shape, N_ACC, M_ACC, args.device, {}, True)
            d = dense[shape]
            print(
                f"  {shape:>12} {'dense':>14} {'':>6} {'':>6} {N_ACC:>6} {d['total']:>7.2f} "
                f"{d['peak']:>5.2f} {unit}"
            )
        d = dense[shape]
        r = run("local", shape, N_ACC, M_ACC, args.device, p, True)
        df = (r["f"] - d["f"]).abs()
        rel = (r["g"] - d["g"]).norm(dim=-1) / d["g"].norm(dim=-1)
        print(
            f"  {shape:>12} {name:>14} {r['levels']:>6} {r['cells']:>6} {r['nmean']:>6.0f} "
            f"{r['total']:>7.2f} {r['peak']:>5.2f} {unit} {float(df.max()):>8.1e} "
            f"{float(rel.quantile(0.99)):>10.1e} {d['total'] / r['total']:>10.2f}x",
            flush=True,
        )
    print("  targets: max|df| <= 2e-3, p99 rel dg <= 1e-2, local faster than dense (ratio > 1)")
    print("  (the ellipsoid is the set the defaults were chosen on; the tori are held out)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sizes", type=int, nargs="*", default=[10_000, 100_000])
    ap.add_argument("--seeds", type=int, nargs="*", default=[1, 2], help="held-out tori")
    ap.add_argument("--queries-per-point", type=int, default=10)
    ap.add_argument("--skip-accuracy", action="store_true")
    ap.add_argument("--skip-scaling", action="store_true")
    args = ap.parse_args()
    unit = "GiB GPU" if args.device.startswith("cuda") else "GiB RSS"
    print(f"device {args.device}, float64, 1 thread, length scale 1")
    print(f"  defaults: {LocalGPIS(KERNEL)!r}")
    if not args.skip_accuracy:
        accuracy(args, unit)
    if args.skip_scaling:
        return
    print(f"\n2. scaling with the default cells, {args.queries_per_point} queries per point")
    print(
        f"  {'N':>8} {'queries':>9} {'levels':>6} {'cells':>7} {'n/cell':>6} {'time s':>8} "
        f"{'cpu s':>8} {'peak':>12}"
    )
    times = []
    for N in args.sizes:
        M = args.queries_per_point * N
        r = run("local", "ellipsoid", N, M, args.device, {}, False)
        times.append((N, r["total"], r["cpu"]))
        print(
            f"  {N:>8} {M:>9} {r['levels']:>6} {r['cells']:>7} {r['nmean']:>6.0f} "
            f"{r['total']:>8.2f} {r['cpu']:>8.2f} {r['peak']:>5.2f} {unit}",
            flush=True,
        )
    for (n0, t0, c0), (n1, t1, c1) in zip(times, times[1:], strict=False):
        print(
            f"  ratio N = {n1} / N = {n0}: time {t1 / t0:.1f}, cpu {c1 / c0:.1f} "
            f"(N ratio {n1 / n0:.0f}; target <= 15)"
        )


if __name__ == "__main__":
    main()
