"""Benchmark LocalGPIS against the dense GPIS; prints accuracy, times and peak memory in one run.

1. Accuracy and speed at N = 3000 points with normals on an ellipsoid about 10 length scales
   across (semi-axes 6, 5, 4 length scales): queries within two length scales of the surface;
   the largest value difference, the 99th percentile of the relative gradient difference
   ``|g_local - g_dense| / |g_dense|`` and the time of condition + ``mean_and_grad`` of both.
2. Scaling: condition + ``mean_and_grad`` at N = 10 000 (100 000 queries) and N = 100 000
   (1 000 000 queries). The ellipsoid grows with sqrt(N) so the surface density stays that of
   case 1 (a larger scene, not a denser scan), which is the regime where local experts are
   linear in N.

Every case runs in a fresh process, float64, one thread; peak memory is that process's maximum
resident set (``resource.getrusage``) minus its resident set before the case.

Usage: python scripts/bench_local.py [--device cpu] [--sizes 10000 100000] [--cell-size 2]
    [--overlap 2.5] [--blend 0.5]   (lengths in length scales; defaults are LocalGPIS's)
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import resource
import time

import torch

from torch_gpis import GPIS, SquaredExponential
from torch_gpis.gp.local import LocalGPIS

AXES = (6.0, 5.0, 4.0)  # semi-axes of the N = 3000 ellipsoid, in length scales
N_ACC = 3000
M_ACC = 20000


def fibonacci_sphere(n: int, dtype) -> torch.Tensor:
    i = torch.arange(n, dtype=dtype) + 0.5
    phi = torch.acos(1 - 2 * i / n)
    theta = math.pi * (1 + 5**0.5) * i
    return torch.stack(
        [torch.cos(theta) * torch.sin(phi), torch.sin(theta) * torch.sin(phi), torch.cos(phi)], -1
    )


def ellipsoid(N: int, device: str, scale: float = 1.0):
    """N points on the ellipsoid with semi-axes ``scale * AXES`` and their outward normals."""
    a = scale * torch.tensor(AXES, dtype=torch.float64)
    u = fibonacci_sphere(N, torch.float64)
    x = u * a
    n = u / a
    n = n / n.norm(dim=-1, keepdim=True)
    return x.to(device), n.to(device)


def near_queries(M: int, device: str, scale: float = 1.0, seed: int = 1):
    """M queries within two length scales of the surface (surface point + offset along n)."""
    g = torch.Generator().manual_seed(seed)
    a = scale * torch.tensor(AXES, dtype=torch.float64)
    u = torch.randn(M, 3, generator=g, dtype=torch.float64)
    u = u / u.norm(dim=-1, keepdim=True)
    n = u / a
    n = n / n.norm(dim=-1, keepdim=True)
    t = 4.0 * torch.rand(M, 1, generator=g, dtype=torch.float64) - 2.0
    return (u * a + t * n).to(device)


KERNEL = SquaredExponential(length_scale=1.0, variance=1.0)


def case(kind: str, N: int, M: int, device: str, params: dict, want_values: bool):
    torch.set_num_threads(1)
    scale = math.sqrt(N / N_ACC)
    x, n = ellipsoid(N, device, scale)
    xq = near_queries(M, device, scale)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if device.startswith("cuda"):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t = time.perf_counter()
    gp = GPIS(KERNEL) if kind == "dense" else LocalGPIS(KERNEL, **params)
    post = gp.condition(x, n, point_noise=1e-4, normal_noise=1e-3)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    t_cond = time.perf_counter() - t
    f, g = post.mean_and_grad(xq)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    total = time.perf_counter() - t
    peak = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 2**20  # KiB -> GiB
    if device.startswith("cuda"):
        peak = torch.cuda.max_memory_allocated() / 2**30
    out = {"cond": t_cond, "total": total, "peak": peak}
    if kind == "local":
        counts = post.cell_counts.double()
        out.update(cells=post.num_cells, nmean=float(counts.mean()), nmax=int(counts.max()))
    if want_values:
        out.update(f=f.cpu(), g=g.cpu())
    return out


def run(*args):
    with mp.get_context("spawn").Pool(1) as pool:
        return pool.apply(case, args)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sizes", type=int, nargs="*", default=[10_000, 100_000])
    ap.add_argument("--queries-per-point", type=int, default=10)
    ap.add_argument("--cell-size", type=float, default=None)
    ap.add_argument("--overlap", type=float, default=None)
    ap.add_argument("--blend", type=float, default=None)
    ap.add_argument("--skip-dense", action="store_true")
    args = ap.parse_args()
    params = {"cell_size": args.cell_size, "overlap": args.overlap, "blend": args.blend}
    model = LocalGPIS(KERNEL, **params)
    print(f"device {args.device}, float64, 1 thread; {model!r}")
    unit = "GiB GPU" if args.device.startswith("cuda") else "GiB RSS"

    print(f"\n1. accuracy at N = {N_ACC} with normals, {M_ACC} queries within 2 l of the surface")
    loc = run("local", N_ACC, M_ACC, args.device, params, True)
    print(
        f"  local: {loc['cells']} cells, {loc['nmean']:.0f} points per cell on average "
        f"(max {loc['nmax']}); condition {loc['cond']:.2f} s, condition + mean_and_grad "
        f"{loc['total']:.2f} s, peak {loc['peak']:.2f} {unit}"
    )
    if not args.skip_dense:
        den = run("dense", N_ACC, M_ACC, args.device, params, True)
        df = (loc["f"] - den["f"]).abs().max()
        rel = (loc["g"] - den["g"]).norm(dim=-1) / den["g"].norm(dim=-1)
        print(
            f"  dense: condition {den['cond']:.2f} s, condition + mean_and_grad "
            f"{den['total']:.2f} s, peak {den['peak']:.2f} {unit}"
        )
        print(f"  max |f_local - f_dense|            {float(df):.2e}   (target <= 2e-3)")
        print(
            f"  p99 |g_local - g_dense| / |g_dense| {float(rel.quantile(0.99)):.2e}   "
            "(target <= 1e-2)"
        )
        print(f"  time dense / local                 {den['total'] / loc['total']:.2f}x")

    print("\n2. scaling, condition + mean_and_grad (surface density of case 1)")
    print(f"  {'N':>8} {'queries':>9} {'cells':>7} {'n/cell':>7} {'time s':>8} {'peak':>8}")
    times = []
    for N in args.sizes:
        M = args.queries_per_point * N
        r = run("local", N, M, args.device, params, False)
        times.append((N, r["total"]))
        print(
            f"  {N:>8} {M:>9} {r['cells']:>7} {r['nmean']:>7.0f} {r['total']:>8.2f} "
            f"{r['peak']:>5.2f} {unit}"
        )
    for (n0, t0), (n1, t1) in zip(times, times[1:], strict=False):
        print(
            f"  time ratio N = {n1} / N = {n0}: {t1 / t0:.1f} (N ratio {n1 / n0:.0f}; target <= 15)"
        )


if __name__ == "__main__":
    main()
