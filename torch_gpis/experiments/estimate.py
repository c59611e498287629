"""``torch-gpis estimate``: the paper's shape-estimation experiment (Sec. IV-A, Figs. 5 and 6).

Objects are either random shapes from the GP prior (``--source gp``, 2-D or 3-D, in the cube
``[-1, 1]^d``) or a mesh from ``pybullet_data`` scaled to hand size (``--source mesh --mesh
bunny``, 3-D, metres). Surface observations are added one by one; after each count the
similarity ``(|E & T| - |E minus T|) / |T|`` of estimate and truth is measured on a grid for every
object, all objects being one batch.

Variants, all on the same objects and the same observation sequence:

* ``touch``: points with normals (tactile model: 5 mm-equivalent location noise relative to a
  unit object, normal noise 0.05), the paper's experiment;
* ``points``: the same points without their normals;
* ``stereo``: a fixed one-sided view (``--stereo-points`` points facing a camera on the ``-x``
  side, location noise 5 % along the viewing ray and 1 % across it, no normals); one value, not a
  curve;
* ``fused``: that view plus the touches (stereo + touch, ``sensors.fuse``'s joint Gaussian).

``--source gp`` estimates with the true prior (as the paper does): ``GPIS(SE(l, 1), 1)``,
normals read as gradients of magnitude ``m_d / l`` (the prior's mean slope) with the slope's
spread added along the normal as noise. Observations enter by :meth:`Posterior.update` (the
Cholesky factor grows by block rows). ``--source mesh`` has no true prior, so each count calls
:func:`torch_gpis.gp.estimator.estimate_shape` (hyperparameters from the marginal likelihood,
batched; its own defaults, not ``fit_shape``'s) at a schedule of counts; its variants are
``touch``, ``points`` and ``touch, no remedy`` (constant bias: the hollow shell).

Outputs in ``--out``: ``summary.json`` (quantiles 5/50/95 % per count and variant, rewritten after
every count), ``fig5.png`` (object, estimates and observed points at several counts),
``fig6.png`` (median with 5 % and 95 % quantiles against the count) and ``compare.png``
(the variants' medians and bands).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from torch_gpis._optional import pyplot, require
from torch_gpis.experiments import _args

QUANTILES = (0.05, 0.5, 0.95)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``torch-gpis estimate``."""
    pos, pint = _args.positive, _args.positive_int
    parser.add_argument("--source", choices=["gp", "mesh"], default="gp")
    parser.add_argument("--mesh", default="bunny", help="pybullet_data mesh (--source mesh)")
    parser.add_argument("--size", type=pos, default=0.1, help="mesh size in metres")
    parser.add_argument("--dim", type=int, choices=[2, 3], default=None,
                        help="--source gp: 2 (default) or 3; --source mesh is 3-D")  # fmt: skip
    parser.add_argument("--objects", type=pint, default=None, help="default 300 (gp), 20 (mesh)")
    parser.add_argument(
        "--max-observations", type=pint, default=None, help="default 30 (gp), 200 (mesh)"
    )
    parser.add_argument("--length-scale", type=pos, default=None, help="GP prior l (gp)")
    parser.add_argument("--stereo-points", type=pint, default=30)
    parser.add_argument(
        "--features", type=pint, default=256, help="random Fourier features of the GP objects"
    )
    parser.add_argument("--resolution", type=_resolution, default=None,
                        help="grid cells per axis (>= 4)")  # fmt: skip
    parser.add_argument("--fit-steps", type=pint, default=None,
                        help="fit_shape Adam steps at most (default: the config)")  # fmt: skip
    parser.add_argument("--seed", type=_args.nonnegative_int, default=0)
    parser.add_argument("--threads", type=pint, default=None, help="torch CPU threads")
    parser.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    parser.add_argument("--out", type=Path, default=Path("results/estimate"))
    _args.add_device(parser, "GP and grid")


def _resolution(text: str) -> int:
    return _args.integer(text, 4)


def validate(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Checks across options; fills in the source-dependent defaults."""
    if args.source == "mesh":
        if args.dim == 2:
            parser.error("argument --dim: --source mesh is 3-D")
        from torch_gpis._optional import require

        data = Path(require("pybullet_data", extra="sim").getDataPath())
        name = args.mesh if Path(args.mesh).suffix else f"{args.mesh}.obj"
        if not (data / name).is_file():
            parser.error(f"argument --mesh: no mesh {name!r} in pybullet_data")
    _args.check_out(parser, "--out", args.out)
    _defaults(args)


def _defaults(args: argparse.Namespace) -> None:
    mesh = args.source == "mesh"
    if args.dim is None or mesh:
        args.dim = 3 if mesh else 2
    if args.objects is None:
        args.objects = 20 if mesh else 300
    if args.max_observations is None:
        args.max_observations = 200 if mesh else 30
    if args.length_scale is None:
        args.length_scale = 0.3 if args.dim == 2 else 0.5
    if args.resolution is None:
        args.resolution = 80 if args.dim == 2 else 24


def _quantiles(sim: torch.Tensor) -> dict[str, float]:
    q = torch.quantile(
        sim.double(), torch.tensor(QUANTILES, dtype=torch.float64, device=sim.device)
    )
    return {"q05": float(q[0]), "median": float(q[1]), "q95": float(q[2])}


class _Recorder:
    """Quantiles per variant and count, written to ``summary.json`` after every count."""

    def __init__(self, out: Path, settings: dict) -> None:
        self.path = out / "summary.json"
        self.data = {"settings": settings, "variants": {}, "seconds": 0.0}
        self.t0 = time.perf_counter()

    def add(self, variant: str, count: int, sim: torch.Tensor) -> None:
        v = self.data["variants"].setdefault(
            variant, {"count": [], "median": [], "q05": [], "q95": []}
        )
        q = _quantiles(sim)
        v["count"].append(count)
        for k in ("median", "q05", "q95"):
            v[k].append(q[k])

    def write(self) -> None:
        self.data["seconds"] = time.perf_counter() - self.t0
        self.path.write_text(json.dumps(self.data, indent=1))


# ------------------------------------------------------------------------------------------------
# observation models (any d)


def _touch(points, normals, c: float, point_std: float, normal_std: float):
    """Touch keywords for ``condition``/``update``: points, normals read as ``c n``.

    The gradient noise is ``c^2 (normal_std^2 I + v n n^T)``: besides the direction noise, the
    true slope differs from ``c`` with relative variance ``v`` (chi-distributed under the prior).
    """
    from torch_gpis.gp.estimator import mean_slope
    from torch_gpis.sensing import tactile

    d = points.shape[-1]
    kw = tactile(points, normals, point_std=point_std, normal_std=normal_std).as_kwargs(c)
    v = d / mean_slope(d) ** 2 - 1.0
    kw["normal_noise"] = kw["normal_noise"] + c * c * v * normals.unsqueeze(-1) * normals.unsqueeze(
        -2
    )
    return kw


def _stereo(points, normals, n_view: int, along: float, across: float, gen):
    """A one-sided view from a camera far along ``-x``: the first ``n_view`` facing points.

    Returns :class:`~torch_gpis.sensing.Observations` (padded with ``mask`` where an object shows
    fewer facing points). Occlusion by other parts is ignored (the objects are mostly convex).
    """
    from torch_gpis.sensing import Observations

    d = points.shape[-1]
    facing = normals[..., 0] < -0.2  # (B, P)
    order = torch.sort((~facing).to(torch.int8), dim=-1, stable=True).indices[..., :n_view]
    take = order.unsqueeze(-1).expand(order.shape + (d,))
    p = torch.gather(points, -2, take)
    mask = torch.gather(facing, -1, order)
    u = torch.zeros(d, dtype=points.dtype, device=points.device)
    u[0] = 1.0
    eye = torch.eye(d, dtype=points.dtype, device=points.device)
    uu = u.unsqueeze(-1) * u
    cov = (along**2 * uu + across**2 * (eye - uu)).expand(p.shape + (d,))
    # the covariance is diagonal in the world frame (the camera looks along +x)
    std = torch.full((d,), across, dtype=p.dtype, device=p.device)
    std[0] = along
    p = p + std * torch.randn(p.shape, generator=gen, dtype=p.dtype, device=p.device)
    lead = p.shape[:-1]
    return Observations(
        points=p,
        point_cov=cov.contiguous(),
        point_noise=torch.full(lead, 1e-6, dtype=p.dtype, device=p.device),
        normals=(-u).expand(p.shape).contiguous(),
        normal_noise=eye.expand(lead + (d, d)).contiguous(),
        mask=mask,
        normal_mask=torch.zeros_like(mask),
        values=torch.zeros(lead, dtype=p.dtype, device=p.device),
    )


# ------------------------------------------------------------------------------------------------
# the two sources


def _gp_objects(args, opts, gen):
    from torch_gpis.geometry.grid import grid_points
    from torch_gpis.geometry.mesh import sample_potential_surface
    from torch_gpis.shapes import RandomShape

    d = args.dim
    shapes = RandomShape(
        args.objects,
        d,
        args.length_scale,
        num_features=args.features,
        generator=gen,
        dtype=opts["dtype"],
        device=opts["device"],
    )
    grid, res, _ = grid_points(-1.0, 1.0, args.resolution, dim=d, **opts)
    f_true = shapes.mean(grid)  # (B, G)
    # extra points for the stereo view's facing subset
    n_pool = args.max_observations + 8 * args.stereo_points
    pts, nrm = sample_potential_surface(
        shapes, n_pool, -1.0, 1.0, resolution=96 if d == 2 else 24, dim=d, generator=gen, **opts
    )
    return f_true, grid, res, pts, nrm


def _similarity(post, grid, truth):
    from torch_gpis.geometry import evaluate_on_grid, similarity_from_inside

    f = evaluate_on_grid(post, grid.expand(truth.shape[0], -1, -1) if grid.dim() == 2 else grid)
    return similarity_from_inside(f < 0, truth, torch.float64), f


def _run_gp(args, opts, gen, rec: _Recorder, progress) -> dict:
    from torch_gpis.gp.estimator import mean_slope
    from torch_gpis.gp.gpis import GPIS
    from torch_gpis.gp.kernels import SquaredExponential

    f_true, grid, res, pool, pool_n = _gp_objects(args, opts, gen)
    truth = f_true < 0
    K = args.max_observations
    pts, nrm = pool[:, :K], pool_n[:, :K]  # random order: the observation sequence
    ls = args.length_scale
    c = mean_slope(args.dim) / ls  # the prior's mean slope: what a unit normal implies
    gp = GPIS(SquaredExponential(length_scale=ls, variance=1.0), 1.0)
    touch_std, normal_std = 0.005, 0.05
    view = _stereo(pool[:, K:], pool_n[:, K:], args.stereo_points, along=0.05, across=0.01, gen=gen)
    view_kw = view.as_kwargs(c)
    view_kw.pop("normals")
    view_kw.pop("normal_mask")
    stereo_post = gp.condition(**view_kw)
    sim_stereo, _ = _similarity(stereo_post, grid, truth)
    rec.add("stereo", args.stereo_points, sim_stereo)
    shown = _plot_counts(K)
    snaps = {"truth": f_true[0].cpu(), "est": {}}
    posts: dict[str, object] = {}
    for k in progress(range(1, K + 1)):
        kw = _touch(pts[:, k - 1 : k], nrm[:, k - 1 : k], c, touch_std, normal_std)
        kw_pts = {key: kw[key] for key in ("point_noise", "mask")}
        if k == 1:
            posts["touch"] = gp.condition(**kw)
            posts["points"] = gp.condition(kw["points"], **kw_pts)
            posts["fused"] = stereo_post.update(**kw)
        else:
            posts["touch"] = posts["touch"].update(**kw)
            posts["points"] = posts["points"].update(kw["points"], **kw_pts)
            posts["fused"] = posts["fused"].update(**kw)
        for name, post in posts.items():
            sim, f = _similarity(post, grid, truth)
            rec.add(name, k, sim)
            if name == "touch" and k in shown:
                snaps["est"][k] = f[0].detach().cpu()
        rec.write()
    return {"grid": grid, "res": res, "snaps": snaps, "points": pts[0].cpu(), "stereo": view}


def _run_mesh(args, opts, gen, rec: _Recorder, progress) -> dict:
    from torch_gpis.geometry.grid import grid_points
    from torch_gpis.geometry.mesh import load_pybullet_mesh, mesh_contains, sample_mesh_surface
    from torch_gpis.gp.estimator import estimate_shape

    mesh = load_pybullet_mesh(args.mesh, size=args.size)
    half = 0.6 * args.size
    grid, res, _ = grid_points(-half, half, args.resolution, dim=3, **opts)
    truth = mesh_contains(mesh, grid).expand(args.objects, -1)
    K = args.max_observations
    meshes = [mesh] * args.objects
    pts, nrm = sample_mesh_surface(meshes, K, generator=gen, **opts)
    # millimetre touches on a 10 cm object: the tactile noise relative to size, as for gp
    jitter = 0.005 * args.size / 2 * torch.randn(pts.shape, generator=gen, **opts)
    pts = pts + jitter
    counts = [k for k in (5, 10, 20, 50, 100, 200, 400) if k < K] + [K]
    shown = set(counts[:: max(1, len(counts) // 4)]) | {counts[-1]}
    snaps = {"truth": mesh_contains(mesh, grid).to(opts["dtype"]) * -2 + 1, "est": {}}
    variants = {"touch": ("ellipsoid", True), "points": ("ellipsoid", False),
                "touch, no remedy": ("none", True)}  # fmt: skip
    for k in progress(counts):
        for name, (remedy, use_normals) in variants.items():
            fit = estimate_shape(
                pts[:, :k],
                nrm[:, :k] if use_normals else None,
                remedy=remedy,
                point_std=1e-3,
                steps=args.fit_steps,
            )
            sim, f = _similarity(fit.posterior, grid, truth)
            rec.add(name, k, sim)
            if name == "touch" and k in shown:
                snaps["est"][k] = f[0].detach().cpu()
        rec.write()
    return {"grid": grid, "res": res, "snaps": snaps, "points": pts[0].cpu(), "stereo": None}


def _plot_counts(K: int) -> list[int]:
    return sorted({k for k in (1, 2, 3, 5, 10, 20, K) if k <= K})


# ------------------------------------------------------------------------------------------------
# figures


def _plt():
    return pyplot()


def _slice(values: torch.Tensor, res: tuple[int, ...]) -> torch.Tensor:
    """A 2-D image of grid values: the grid itself in 2-D, the middle z-slice in 3-D."""
    v = values.reshape(res)
    return v if len(res) == 2 else v[:, :, res[2] // 2]


def _fig5(path: Path, state: dict, extent, title: str) -> None:
    plt = _plt()
    snaps, res = state["snaps"], state["res"]
    ks = sorted(snaps["est"])
    fig, axes = plt.subplots(1, len(ks) + 1, figsize=(2.6 * (len(ks) + 1), 2.9), squeeze=False)
    axes = axes[0]
    images = [("object", snaps["truth"])] + [(f"{k} obs.", snaps["est"][k]) for k in ks]
    pts = state["points"].double()
    for ax, (name, v) in zip(axes, images, strict=True):
        img = _slice(v.double(), res).T.numpy()
        ax.imshow(img < 0, origin="lower", extent=extent, cmap="Greys", vmin=0, vmax=1.6)
        ax.contour(img, [0.0], colors="tab:red", extent=extent, linewidths=0.8)
        if name != "object":
            k = int(name.split()[0])
            p = pts[:k]
            if len(res) == 3:  # only the points near the shown middle slice (z ~ 0)
                p = p[p[:, 2].abs() < 0.15 * (extent[1] - extent[0])]
            ax.scatter(p[:, 0], p[:, 1], s=8, c="k")
        ax.set_title(name, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _bands(ax, rec: _Recorder, names, colors) -> None:
    for name, col in zip(names, colors, strict=False):
        v = rec.data["variants"].get(name)
        if v is None:
            continue
        if len(v["count"]) == 1:
            ax.axhline(v["median"][0], color=col, ls="--", label=f"{name} ({v['count'][0]} pts)")
            ax.axhspan(v["q05"][0], v["q95"][0], color=col, alpha=0.12)
            continue
        ax.plot(v["count"], v["median"], color=col, label=f"{name} median")
        ax.fill_between(v["count"], v["q05"], v["q95"], color=col, alpha=0.2)
    ax.set_xlabel("number of observations")
    ax.set_ylabel("similarity")
    ax.set_ylim(-1.0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")


def _figures(out: Path, rec: _Recorder, state: dict, args) -> None:
    plt = _plt()
    lim = 0.6 * args.size if args.source == "mesh" else 1.0
    what = f"{args.mesh} ({args.size} m)" if args.source == "mesh" else f"GP prior, {args.dim}-D"
    _fig5(
        out / "fig5.png", state, [-lim, lim, -lim, lim], f"{what}: estimate (points with normals)"
    )
    fig, ax = plt.subplots(figsize=(5, 3.6))
    _bands(ax, rec, ["touch"], ["tab:blue"])
    ax.set_title(f"{what}: median, 5 % and 95 % quantiles ({args.objects} objects)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "fig6.png", dpi=100)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 4))
    names = list(rec.data["variants"])
    _bands(ax, rec, names, ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple"])
    ax.set_title(f"{what}: variants on the same objects", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "compare.png", dpi=100)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    """Run the experiment; returns the process exit code."""
    tqdm = require("tqdm", extra="eval").tqdm

    _defaults(args)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    opts = {"dtype": getattr(torch, args.dtype), "device": args.device}
    gen = torch.Generator(device=args.device).manual_seed(args.seed)
    settings = {
        k: (str(v) if isinstance(v, (Path, torch.device)) else v) for k, v in vars(args).items()
    }
    rec = _Recorder(out, settings)

    def progress(it):
        return tqdm(it, desc=f"estimate {args.source}", unit="count", leave=False)

    if args.source == "gp":
        state = _run_gp(args, opts, gen, rec, progress)
    else:
        state = _run_mesh(args, opts, gen, rec, progress)
    rec.write()
    _figures(out, rec, state, args)
    _print_table(rec)
    print(
        f"wrote {out}/summary.json, fig5.png, fig6.png, compare.png in {rec.data['seconds']:.1f} s"
    )
    return 0


def _print_table(rec: _Recorder) -> None:
    variants = rec.data["variants"]
    names = [n for n, v in variants.items() if len(v["count"]) > 1]
    print("count  " + "  ".join(f"{n + ' (5/50/95 %)':>24}" for n in names))
    for i, k in enumerate(variants[names[0]]["count"]):
        row = [
            " ".join(f"{variants[n][q][i]:6.3f}" for q in ("q05", "median", "q95")) for n in names
        ]
        print(f"{k:5d}  " + "  ".join(f"{r:>24}" for r in row))
    for n, v in variants.items():
        if len(v["count"]) == 1:
            print(f"{n} alone ({v['count'][0]} points): {v['q05'][0]:.3f} {v['median'][0]:.3f} "
                  f"{v['q95'][0]:.3f}")  # fmt: skip
