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

Case 1 runs two cell settings: ``accurate`` (meant to meet the accuracy targets) and ``fast``
(the one the scaling runs use); both print their accuracy against the dense posterior, the
offsets' breakdown shows where the relative gradient error comes from (it is ill-conditioned
1-2 length scales outside, where the dense gradient nearly vanishes).

Usage: python scripts/bench_local.py [--device cpu] [--sizes 10000 100000]
    [--accurate c,b,m] [--fast c,b,m]   (cell_size, blend, overlap in length scales)
The scaling of the accurate cells: --skip-accuracy --fast 2,0.5,2 --sizes 3000 10000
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
    cuda = device.startswith("cuda")
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t = time.perf_counter()
    gp = GPIS(KERNEL) if kind == "dense" else LocalGPIS(KERNEL, **params)
    post = gp.condition(x, n, point_noise=1e-4, normal_noise=1e-3)
    f, g = post.mean_and_grad(xq)  # local experts are conditioned here, on first use
    if cuda:
        torch.cuda.synchronize()
    total = time.perf_counter() - t
    peak = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 2**20  # KiB -> GiB
    if cuda:
        peak = torch.cuda.max_memory_allocated() / 2**30
    out = {"total": total, "peak": peak}
    if kind == "local":
        counts = post.cell_counts.double()
        out.update(cells=post.num_cells, nmean=float(counts.mean()), nmax=int(counts.max()))
    if want_values:
        out.update(f=f.cpu(), g=g.cpu())
    return out


def run(*args):
    with mp.get_context("spawn").Pool(1) as pool:
        return pool.apply(case, args)


def lengths(text: str) -> dict:
    c, b, m = (float(v) for v in text.split(","))
    return {"cell_size": c, "blend": b, "overlap": m}


def accuracy(args, sets: dict, unit: str) -> None:
    """Case 1: dense against both local settings at N = 3000."""
    print(f"\n1. N = {N_ACC} with normals on an ellipsoid {AXES}, {M_ACC} queries within 2 l")
    g0 = torch.Generator().manual_seed(1)  # the offsets near_queries drew, for the breakdown
    torch.randn(M_ACC, 3, generator=g0, dtype=torch.float64)
    t = 4.0 * torch.rand(M_ACC, generator=g0, dtype=torch.float64) - 2.0
    den = None if args.skip_dense else run("dense", N_ACC, M_ACC, args.device, {}, True)
    hdr = f"  {'model':>9} {'cells':>6} {'n/cell':>7} {'time s':>7} {'peak':>13}"
    if den is not None:
        hdr += f" {'max|df|':>8} {'p99 rel dg':>10} {'p99 dg/max(|g|,.1)':>19}"
    print(hdr)
    if den is not None:
        print(f"  {'dense':>9} {'':>6} {N_ACC:>7} {den['total']:>7.2f} {den['peak']:>5.2f} {unit}")
    for name, p in sets.items():
        r = run("local", N_ACC, M_ACC, args.device, p, True)
        line = (
            f"  {name:>9} {r['cells']:>6} {r['nmean']:>7.0f} {r['total']:>7.2f} "
            f"{r['peak']:>5.2f} {unit}"
        )
        if den is not None:
            df = (r["f"] - den["f"]).abs()
            dg = (r["g"] - den["g"]).norm(dim=-1)
            gn = den["g"].norm(dim=-1)
            rel = dg / gn
            line += (
                f" {float(df.max()):>8.1e} {float(rel.quantile(0.99)):>10.1e} "
                f"{float((dg / gn.clamp_min(0.1)).quantile(0.99)):>19.1e}"
                f"   dense/local time {den['total'] / r['total']:.2f}x"
            )
            print(line)
            for lo in (-2, -1, 0, 1):
                s = (t >= lo) & (t < lo + 1)
                print(
                    f"  {'':>9}   offset [{lo:+d}, {lo + 1:+d}) l: max|df| {float(df[s].max()):.1e}"
                    f", p99 rel dg {float(rel[s].quantile(0.99)):.1e}, "
                    f"min |g_dense| {float(gn[s].min()):.3f}"
                )
        else:
            print(line)
    if den is not None:
        print("  targets: max|df| <= 2e-3, p99 rel dg <= 1e-2, local faster than dense")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sizes", type=int, nargs="*", default=[10_000, 100_000])
    ap.add_argument("--queries-per-point", type=int, default=10)
    ap.add_argument(
        "--accurate",
        type=lengths,
        default=lengths("2,0.5,2"),
        help="cell_size,blend,overlap (length scales) of the accuracy case",
    )
    ap.add_argument(
        "--fast",
        type=lengths,
        default=lengths("1,0.5,0.5"),
        help="cell_size,blend,overlap of the scaling runs (also measured in case 1)",
    )
    ap.add_argument("--cache-gib", type=float, default=2.0, help="LocalGPIS cache_bytes")
    ap.add_argument("--skip-dense", action="store_true")
    ap.add_argument("--skip-accuracy", action="store_true", help="only the scaling runs")
    args = ap.parse_args()
    cache = int(args.cache_gib * 2**30)
    sets = {"accurate": args.accurate, "fast": args.fast}
    for p in sets.values():
        p["cache_bytes"] = cache
    unit = "GiB GPU" if args.device.startswith("cuda") else "GiB RSS"
    print(f"device {args.device}, float64, 1 thread, length scale 1, cache {args.cache_gib} GiB")
    for name, p in sets.items():
        print(f"  {name}: {LocalGPIS(KERNEL, **p)!r}")

    if not args.skip_accuracy:
        accuracy(args, sets, unit)

    print(f"\n2. scaling with the fast cells, {args.queries_per_point} queries per point")
    print(f"  {'N':>8} {'queries':>9} {'cells':>7} {'n/cell':>7} {'time s':>8} {'peak':>13}")
    times = []
    for N in args.sizes:
        M = args.queries_per_point * N
        r = run("local", N, M, args.device, sets["fast"], False)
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
