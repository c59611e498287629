"""Benchmark one reach-and-grasp controller step against bare forward kinematics (ratios, one run).

A step is: kinematics of all tracked points (FK, joint twists), the potential's value, gradient
and Hessian at the palm, tips and collision probes, all task variables (their normal
equations), and the batched solve. For B = 1, 64, 1024 (and 16384 on a GPU) the script prints
the step time, pytorch-kinematics' bare ``forward_kinematics_tensor`` of the same URDF, their
ratio, and the split per phase; then the GP-driven step (a GPIS posterior with 800
observations: 200 surface points with normals) with the potential's value, gradient and Hessian
at the hand points against the bare kernel sums they need (hand-written below and checked
against the posterior).

Every timing is the median of ``--repeats`` rounds, and each round times all contenders one
after another, so a ratio compares calls made under the same machine load. On the CPU the clock
is the thread's CPU time (one thread): on a shared machine, wall time also counts the time the
process waits for a core.

The GP part stops at B = 1024: its pairwise `(B, M, N, 3)` tensors at B = 16384 (21 hand points,
800 observations) would take tens of GB.

With ``--compile`` the script instead compares ``torch.compile`` against eager for the GP
posterior's value/gradient/Hessian at the hand points and for the whole GP-driven step, at
B = 1 and B = 1024 (``--backend``: inductor by default; the first call, which compiles, is
timed separately in wall time). Input checks that read tensor values (finiteness, the
factorisation's status) break the compiled graph into pieces, so the step runs as several
compiled graphs with eager code between them.

Usage: python scripts/bench_control.py [--device cpu|cuda] [--dtype float64|float32]
       [--repeats N] [--threads T] [--skip-gp] [--compile [--backend NAME]]
"""

from __future__ import annotations

import argparse
import statistics
import time
from functools import partial

import torch

from torch_gpis.control import ReachGraspController
from torch_gpis.control.robot import Robot
from torch_gpis.gp.gpis import GPIS
from torch_gpis.gp.kernels import SquaredExponential
from torch_gpis.shapes import Sphere


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def interleaved(fns: dict, device: torch.device, repeats: int) -> dict[str, float]:
    """Median wall time of each function; every round calls all of them once, in turn."""
    for fn in fns.values():  # warm-up (memoised constants, allocator)
        fn()
    clock = time.perf_counter if device.type == "cuda" else time.thread_time
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            sync(device)
            t0 = clock()
            fn()
            sync(device)
            times[name].append(clock() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def start(robot: Robot, batch: int, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Start postures near home and the palm position of the first one."""
    g = torch.Generator().manual_seed(batch)
    q = robot.home(batch) + 0.05 * (torch.rand(batch, robot.n_joints, generator=g) - 0.5)
    q = q.to(dtype=dtype, device=device)
    kin = robot.forward(q[:1], jacobian=False)
    return q, kin.pos[0, 0] + 0.07 * kin.z[0, 0]  # 7 cm below the palm


def phases(ctl: ReachGraspController, pot, q, approach) -> dict:
    """The step's phases as separate calls (the step is their composition)."""
    robot, idx = ctl.robot, torch.tensor(ctl.field_points, device=q.device)
    kin = robot.kinematics(q)
    x = kin.pos[:, idx]
    fgh = pot.mean_grad_hess(x)
    a, b, res, rho, tips = ctl.fused.normal_equations(q, kin, fgh, approach)

    def tasks():
        ctl.fused.normal_equations(q, kin, fgh, approach)
        ctl.fused.diagnostics(res, rho)

    def solve():
        dq = ctl._regularised_solve(a.clone(), b, q, None, None)
        ctl._finish(q, dq, None, None, {}, {}, tips)

    return {
        "kinematics": lambda: robot.kinematics(q),
        "potential": lambda: pot.mean_grad_hess(x),
        "tasks": tasks,
        "solve": solve,
    }


def bench_parametric(batches, dtype, device, repeats: int) -> None:
    robot = Robot()
    ctl = ReachGraspController(robot)
    chain = robot._chain(dtype, device)
    print(f"\ncontroller step on a parametric sphere, {dtype}, {device}, "
          f"{torch.get_num_threads()} CPU thread(s); FK = pytorch-kinematics "
          "forward_kinematics_tensor of the same URDF")  # fmt: skip
    head = f"{'B':>6} {'FK ms':>8} {'step ms':>8} {'step/FK':>8} {'us/robot':>9}"
    print(head + "   split: kinematics potential tasks solve")
    for batch in batches:
        q, c = start(robot, batch, dtype, device)
        pot = Sphere(c.expand(batch, 3).clone(), 0.04)
        theta = robot.to_urdf(q)
        fns = {
            "fk": partial(chain.forward_kinematics_tensor, theta),
            "step": partial(ctl.step, pot, q),
        }
        if getattr(ctl, "fused", None) is not None:
            fns.update(phases(ctl, pot, q, None))
        n = repeats if batch < 1024 else max(5, repeats // 3)
        t = interleaved(fns, device, n)
        ratio = t["step"] / t["fk"]
        line = (f"{batch:>6} {t['fk'] * 1e3:8.3f} {t['step'] * 1e3:8.3f} {ratio:8.2f} "
                f"{t['step'] / batch * 1e6:9.2f}")  # fmt: skip
        if "tasks" in t:
            parts = {k: t[k] for k in ("kinematics", "potential", "tasks", "solve")}
            tot = sum(parts.values())
            line += "   " + " ".join(f"{k[:4]} {v / tot:4.0%}" for k, v in parts.items())
            line += f"  (phases sum to {tot / t['step']:.2f} of the step)"
        print(line)


def bare_sums(x, sites, av, ag, ls: float, s2: float, prior: float):
    """Value, gradient and Hessian of ``prior + sum_n cov(f(x), obs_n) w_n`` for the SE kernel.

    The minimal pairwise work: ``r = x - x_n``, ``e = s2 exp(c |r|^2)`` (``c = -1 / 2 l^2``),
    ``t = e (a - 2 c r.b)``; then ``f = prior + sum t``, ``grad = 2c (sum t r - sum e b)``,
    ``hess = 4c^2 (sum t r r^T - sum e (r b^T + b r^T)) + 2c (sum t) I``.
    """
    c = -0.5 / ls**2
    r = x.unsqueeze(-2) - sites  # (B, M, N, 3)
    e = s2 * torch.exp(c * r.square().sum(-1))  # (B, M, N)
    t = e * (av - 2.0 * c * (r * ag).sum(-1))
    f = prior + t.sum(-1)
    g = 2.0 * c * ((t.unsqueeze(-2) @ r).squeeze(-2) - e @ ag)
    eye = torch.eye(3, dtype=x.dtype, device=x.device)
    rb = (r * e.unsqueeze(-1)).mT @ ag  # sum e r b^T  (B, M, 3, 3)
    h = 4.0 * c * c * ((r * t.unsqueeze(-1)).mT @ r) + (2.0 * c * t.sum(-1))[..., None, None] * eye
    h = h - 4.0 * c * c * (rb + rb.mT)
    return f, g, h


def bare_sums_expanded(x, sites, av, ag, ls: float, s2: float, prior: float):
    """:func:`bare_sums` with only `(B, M, N)` pairwise tensors: every site sum is a matmul.

    ``|r|^2 = |q|^2 - 2 q.y + |y|^2`` and ``r.b = q.b - y.b`` with ``q``, ``y`` centred on the
    sites' mean (translation invariance, so the expansion loses no precision to the object's
    offset); the Hessian's ``sum t r r^T`` and ``sum e r b^T`` expand into ``q``-terms and
    site moments ``t @ vec(y y^T)``, ``e @ vec(y b^T)``. No `(B, M, N, 3)` difference is formed.
    """
    c = -0.5 / ls**2
    o = sites.mean(-2)
    y, qx = sites - o, x - o
    s = (qx.square().sum(-1, keepdim=True) - 2.0 * qx @ y.mT) + y.square().sum(-1)
    e = s2 * torch.exp(c * s.clamp_min(0.0))
    t = e * (av - 2.0 * c * (qx @ ag.mT - (y * ag).sum(-1)))
    ts = t.sum(-1, keepdim=True)
    ty, eb = t @ y, e @ ag  # sum t y, sum e b
    g = 2.0 * c * (qx * ts - ty - eb)
    outer = qx.unsqueeze(-1) * qx.unsqueeze(-2)
    yy = (y.unsqueeze(-1) * y.unsqueeze(-2)).flatten(-2)  # (N, 9) site moments
    yb = (y.unsqueeze(-1) * ag.unsqueeze(-2)).flatten(-2)
    qty = qx.unsqueeze(-1) * ty.unsqueeze(-2)
    trr = outer * ts[..., None] - qty - qty.mT + (t @ yy).unflatten(-1, (3, 3))
    erb = qx.unsqueeze(-1) * eb.unsqueeze(-2) - (e @ yb).unflatten(-1, (3, 3))
    eye = torch.eye(3, dtype=x.dtype, device=x.device)
    h = 4.0 * c * c * (trr - erb - erb.mT) + (2.0 * c * ts)[..., None] * eye
    return prior + ts[..., 0], g, h


def bench_gp(batches, dtype, device, repeats: int) -> None:
    robot = Robot()
    ctl = ReachGraspController(robot)
    chain = robot._chain(dtype, device)
    ls, s2 = 0.05, 1.0
    print(f"\nGP-driven step: GPIS posterior, 800 observations (200 surface points with normals), "
          f"{dtype}, {device}; 'bare' = the kernel sums written out")  # fmt: skip
    print("'bare' forms the differences r (B, M, N, 3); 'expanded' only (B, M, N) tensors "
          "(bare_sums_expanded); both checked against the posterior")  # fmt: skip
    print(f"{'B':>6} {'FK ms':>8} {'step ms':>8} {'step/FK':>8} {'pot. ms':>8} {'bare ms':>8} "
          f"{'pot/bare':>9} {'exp. ms':>8} {'pot/exp':>8}   split: kinematics potential tasks "
          "solve")  # fmt: skip
    for batch in batches:
        q, c = start(robot, batch, dtype, device)
        sphere = Sphere(c[None], 0.04)
        gen = torch.Generator(device=device).manual_seed(0)
        pts, nrm = sphere.sample_surface(200, generator=gen)
        gp = GPIS(SquaredExponential(length_scale=ls, variance=s2), prior_mean=1.0)
        post = gp.condition(pts[0], normals=nrm[0], point_noise=1e-4, normal_noise=0.3 * 9.0,
                            normal_scale=3.0)  # fmt: skip  # one object, all robots
        approach = pts[0].mean(0).expand(batch, 3).clone()
        sites, av, ag = post._term
        x = robot.forward(q, jacobian=False).pos[:, ctl.field_points].contiguous()
        ref = post.mean_grad_hess(x)
        for bare in (bare_sums, bare_sums_expanded):
            got = bare(x, sites, av, ag, ls, s2, 1.0)
            for r_, g_ in zip(ref, got, strict=True):
                torch.testing.assert_close(g_, r_, atol=1e-8, rtol=1e-7)
        theta = robot.to_urdf(q)
        fns = {
            "fk": partial(chain.forward_kinematics_tensor, theta),
            "step": partial(ctl.step, post, q, approach=approach),
            "pot": partial(post.mean_grad_hess, x),
            "bare": partial(bare_sums, x, sites, av, ag, ls, s2, 1.0),
            "expanded": partial(bare_sums_expanded, x, sites, av, ag, ls, s2, 1.0),
        }
        fused = getattr(ctl, "fused", None) is not None
        if fused:
            fns.update(phases(ctl, post, q, approach))
        n = repeats if batch < 1024 else max(5, repeats // 3)
        t = interleaved(fns, device, n)
        parts = {k: t.get(k, 0.0) for k in ("kinematics", "potential", "tasks", "solve")}
        tot = sum(parts.values()) or 1.0
        print(f"{batch:>6} {t['fk'] * 1e3:8.3f} {t['step'] * 1e3:8.3f} {t['step'] / t['fk']:8.2f} "
              f"{t['pot'] * 1e3:8.3f} {t['bare'] * 1e3:8.3f} {t['pot'] / t['bare']:9.2f} "
              f"{t['expanded'] * 1e3:8.3f} {t['pot'] / t['expanded']:8.2f}   "
              + " ".join(f"{k[:4]} {v / tot:4.0%}" for k, v in parts.items()))  # fmt: skip


def bench_compile(batches, dtype, device, repeats: int, backend: str) -> None:
    robot = Robot()
    ctl = ReachGraspController(robot)
    print(f"\ntorch.compile (backend {backend!r}) against eager: GPIS posterior with 800 "
          f"observations, {dtype}, {device}, {torch.get_num_threads()} CPU thread(s)")  # fmt: skip
    print(f"{'B':>6} {'call':<16} {'eager ms':>9} {'compiled ms':>12} {'eager/comp':>11} "
          f"{'compile s':>10} {'max |diff|':>11}")  # fmt: skip
    for batch in batches:
        q, c = start(robot, batch, dtype, device)
        sphere = Sphere(c[None], 0.04)
        gen = torch.Generator(device=device).manual_seed(0)
        pts, nrm = sphere.sample_surface(200, generator=gen)
        gp = GPIS(SquaredExponential(length_scale=0.05, variance=1.0), prior_mean=1.0)
        post = gp.condition(pts[0], normals=nrm[0], point_noise=1e-4, normal_noise=0.3 * 9.0,
                            normal_scale=3.0)  # fmt: skip
        approach = pts[0].mean(0).expand(batch, 3).clone()
        x = robot.forward(q, jacobian=False).pos[:, ctl.field_points].contiguous()

        def step(q, post=post, approach=approach):
            r = ctl.step(post, q, approach=approach)
            return r.q, r.dq, r.tip_distance

        calls = {"mean_grad_hess": (post.mean_grad_hess, x), "step": (step, q)}
        for name, (fn, arg) in calls.items():
            torch._dynamo.reset()
            compiled = torch.compile(fn, backend=backend, dynamic=False)
            sync(device)
            t0 = time.perf_counter()
            out = compiled(arg)
            sync(device)
            t_compile = time.perf_counter() - t0
            diff = max(float((a - b).abs().max()) for a, b in zip(out, fn(arg), strict=True))
            n = repeats if batch < 1024 else max(5, repeats // 3)
            t = interleaved({"eager": partial(fn, arg), "compiled": partial(compiled, arg)},
                            device, n)  # fmt: skip
            print(f"{batch:>6} {name:<16} {t['eager'] * 1e3:9.3f} {t['compiled'] * 1e3:12.3f} "
                  f"{t['eager'] / t['compiled']:11.2f} {t_compile:10.1f} {diff:11.2e}")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    parser.add_argument("--repeats", type=int, default=21)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--skip-gp", action="store_true", help="parametric step only")
    parser.add_argument("--compile", action="store_true", help="compiled against eager only")
    parser.add_argument("--backend", default="inductor", help="torch.compile backend")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype)
    if args.compile:
        bench_compile([1, 1024], dtype, device, args.repeats, args.backend)
        return
    batches = [1, 64, 1024] + ([16384] if device.type == "cuda" else [])
    bench_parametric(batches, dtype, device, args.repeats)
    if not args.skip_gp:
        bench_gp([b for b in batches if b <= 1024], dtype, device, args.repeats)


if __name__ == "__main__":
    main()
