"""Benchmark the GP core; prints ratios measured in one run.

1. condition + predict (mean, gradient, variance at M queries) with normals, float64, against
   (a) the straightforward dense way (joint covariance from autograd derivatives of the scalar
   kernel, then Cholesky; mean gradient by autograd) and (b) the floor: a bare Cholesky of a
   same-sized SPD matrix plus one triangular solve with M right-hand sides.
   Peak memory is the growth of the resident set of a fresh process running only that case.
2. ``update`` with 4 new points on N points versus a fresh ``condition``.
3. B objects x N points batched versus a Python loop.

Usage: python scripts/bench_gp.py [--sizes 250 1000 2000] [--queries 4096] [--skip-dense-above N]
    [--device cpu|cuda (part 3)] [--batch-only]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import time

import torch

from torch_gpis import GPIS, SquaredExponential


def data(N: int, seed: int = 0, batch=()):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(*batch, N, 3, generator=g, dtype=torch.float64)
    n = x / x.norm(dim=-1, keepdim=True)
    return n, n  # points on the unit sphere with their normals


def queries(M: int):
    g = torch.Generator().manual_seed(1)
    return 1.5 * torch.rand(M, 3, generator=g, dtype=torch.float64) - 0.75


KERNEL = SquaredExponential(length_scale=0.5, variance=1.0)


def run_ours(N: int, M: int):
    x, n = data(N)
    xq = queries(M)
    t = time.perf_counter()
    post = GPIS(KERNEL).condition(x, n, point_noise=1e-4, normal_noise=1e-3)
    f, g = post.mean_and_grad(xq)
    v = post.variance(xq)
    return time.perf_counter() - t, float(f.sum() + g.sum() + v.sum())


def run_dense(N: int, M: int):
    """The straightforward way: every covariance entry by autograd of the scalar kernel."""
    from torch.func import grad, jacfwd, vmap

    x, n = data(N)
    xq = queries(M)
    t = time.perf_counter()

    def k(a, b):
        return KERNEL(a[None], b[None])[0, 0]

    def pair_block(a, b):  # (1 + d) x (1 + d): [f, grad f](a) vs [f, grad f](b)
        kv = k(a, b)
        kg = grad(k, 1)(a, b)
        gk = grad(k, 0)(a, b)
        gg = jacfwd(grad(k, 0), 1)(a, b)
        top = torch.cat([kv[None], kg])
        bot = torch.cat([gk[:, None], gg], 1)
        return torch.cat([top[None], bot], 0)

    blocks = vmap(lambda a: vmap(lambda b: pair_block(a, b))(x))(x)  # (N, N, 4, 4)
    K = blocks.permute(0, 2, 1, 3).reshape(4 * N, 4 * N)
    K = K + torch.diag(torch.tensor([1e-4, 1e-3, 1e-3, 1e-3], dtype=K.dtype).repeat(N))
    y = torch.cat([-torch.ones(N, 1, dtype=K.dtype), n], 1).flatten()
    L = torch.linalg.cholesky(K)
    alpha = torch.cholesky_solve(y[:, None], L)[:, 0]

    def kstar(q):
        return vmap(lambda b: torch.cat([k(q, b)[None], grad(k, 1)(q, b)]))(x).flatten()

    def mean(q):
        return 1.0 + kstar(q) @ alpha

    f = vmap(mean)(xq)
    g = vmap(grad(mean))(xq)
    ks = vmap(kstar)(xq)
    w = torch.linalg.solve_triangular(L, ks.T, upper=False)
    v = 1.0 - w.square().sum(0)
    return time.perf_counter() - t, float(f.sum() + g.sum() + v.sum())


def run_floor(N: int, M: int):
    n = 4 * N
    g = torch.Generator().manual_seed(2)
    A = torch.randn(n, n, generator=g, dtype=torch.float64)
    A = A @ A.T / n + torch.eye(n, dtype=torch.float64)
    B = torch.randn(n, M, generator=g, dtype=torch.float64)
    t = time.perf_counter()
    L = torch.linalg.cholesky(A)
    X = torch.linalg.solve_triangular(L, B, upper=False)
    return time.perf_counter() - t, float(X[0, 0])


CASES = {"ours": run_ours, "dense": run_dense, "floor": run_floor}


def _child(name, N, M, q):
    torch.set_num_threads(q.get())
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    dt, _ = CASES[name](N, M)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    q.put((dt, (peak - base) / 1024.0))


def measure(name: str, N: int, M: int, threads: int):
    """Run one case in a fresh process; return (seconds, peak MiB above the start)."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    q.put(threads)
    p = ctx.Process(target=_child, args=(name, N, M, q))
    p.start()
    p.join()
    return q.get()


def bench_update(N: int):
    x, n = data(N + 4, seed=3)
    gp = GPIS(KERNEL)
    post = gp.condition(x[:N], n[:N])
    reps = 5
    t = time.perf_counter()
    for _ in range(reps):
        post.update(x[N:], n[N:])
    t_update = (time.perf_counter() - t) / reps
    t = time.perf_counter()
    gp.condition(x, n)
    t_fresh = time.perf_counter() - t
    return t_update, t_fresh


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench_batch(B: int, N: int, M: int = 256, normals: bool = True, device="cpu"):
    device = torch.device(device)
    x, n = data(N, seed=4, batch=(B,))
    x, n = x.to(device), n.to(device)
    n = n if normals else None
    xq = queries(M).to(device).expand(B, M, 3)
    gp = GPIS(KERNEL)
    gp.condition(x[:1], None if n is None else n[:1]).variance(xq[:1])  # warm-up
    _sync(device)
    t = time.perf_counter()
    post = gp.condition(x, n)
    post.mean_and_grad(xq)
    post.variance(xq)
    _sync(device)
    t_batch = time.perf_counter() - t
    t = time.perf_counter()
    for b in range(B):
        p = gp.condition(x[b], None if n is None else n[b])
        p.mean_and_grad(xq[b])
        p.variance(xq[b])
    _sync(device)
    t_loop = time.perf_counter() - t
    return t_batch, t_loop


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[250, 1000, 2000])
    ap.add_argument("--queries", type=int, default=4096)
    ap.add_argument("--skip-dense-above", type=int, default=2000)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--device", default="cpu", help="device of the batched-vs-loop part (3)")
    ap.add_argument("--batch-only", action="store_true", help="only part 3 (batched vs loop)")
    args = ap.parse_args()
    M = args.queries
    print(f"torch {torch.__version__}, {args.threads} threads, float64, M = {M} queries, d = 3")
    if args.batch_only:
        torch.set_num_threads(args.threads)
        bench_batches(args.device)
        return
    print("\n1) condition + predict (mean, grad, variance), points with normals (4N x 4N Gram)")
    print(
        f"{'N':>6} {'ours s':>8} {'dense s':>8} {'floor s':>8} {'dense/ours':>10} "
        f"{'ours/floor':>10} {'ours MiB':>9} {'floor MiB':>9} {'mem ratio':>9}"
    )
    for N in args.sizes:
        to, mo = measure("ours", N, M, args.threads)
        tf, mf = measure("floor", N, M, args.threads)
        if N <= args.skip_dense_above:
            td, _ = measure("dense", N, M, args.threads)
            d_s, d_r = f"{td:8.2f}", f"{td / to:10.1f}"
        else:
            d_s, d_r = f"{'-':>8}", f"{'-':>10}"
        print(
            f"{N:6d} {to:8.2f} {d_s} {tf:8.2f} {d_r} {to / tf:10.2f} {mo:9.0f} {mf:9.0f} "
            f"{mo / max(mf, 1.0):9.2f}"
        )
    N = max(args.sizes)
    tu, tfresh = bench_update(N)
    print(
        f"\n2) update with 4 new points on N = {N}: {tu * 1e3:.1f} ms vs fresh condition "
        f"{tfresh * 1e3:.0f} ms -> {tfresh / tu:.1f}x faster"
    )
    bench_batches(args.device)


def bench_batches(device: str) -> None:
    for normals in (True, False):
        tb, tl = bench_batch(64, 200, normals=normals, device=device)
        what = "points + normals (800 x 800 Gram)" if normals else "points only (200 x 200 Gram)"
        print(
            f"\n3) device {device}: B = 64 objects x N = 200, {what}, condition + predict at "
            f"256 queries: batched {tb:.2f} s, loop {tl:.2f} s -> {tl / tb:.1f}x faster"
        )


if __name__ == "__main__":
    main()
