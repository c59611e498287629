"""fit_shape against Open3D's screened Poisson reconstruction, with the GP's calibration.

Usage: python scripts/bench_poisson.py [--meshes bunny duck ...] [--counts 25 50 100 200 400]
           [--modes normals points one-sided one-sided-free] [--repeats 3] [--out DIR]
           [--calibration JSON]
       python scripts/bench_poisson.py --tune [--out DIR]     (the GP's grid fields only)
       python scripts/bench_poisson.py --fit-from DIR [DIR ...] --out DIR  (fit the calibration)
       python scripts/bench_poisson.py --recalibrate [--calibration JSON] --out DIR
       python scripts/bench_poisson.py --time-fit 400 [--threads 1]   (seconds of one fit)
``--point-noise S`` and ``--normal-noise S`` give both methods noisy observations instead of
exact surface samples (:func:`add_sensor_noise`; the free space stays rendered from the mesh);
``--tell-noise`` gives ``fit_shape`` those noise levels (:func:`told_noise`).
``--kernel NAME`` (a kernel class of ``torch_gpis.gp.kernels``) and ``--fit-points N`` give
``fit_shape`` another kernel or likelihood subset than its defaults (``FIT_SHAPE_DEFAULTS``), in
every mode, for --time-fit too: the variants of docs/experiments.md, run from the repository.
Needs the optional benchmark dependency open3d (pip install open3d, or the `bench` extra)
besides the mesh, sim and viz extras (not for --tune, --fit-from and --time-fit).
``--device cuda`` runs the GP (fits, grid fields, inside tests and measures) there; the surface
draws are made on the CPU (the same points on every device) and Open3D's Poisson stays on the
CPU; ``fields.pt`` holds CPU tensors, so --fit-from and --recalibrate run on the CPU.

For each pybullet_data mesh (scaled to --size, default 0.1 m), point count, observation mode and
draw (all draws of a count are one batch for the GP), from the same surface points:

* ``gp``: ``fit_shape(points, normals)`` (modes ``normals`` and ``one-sided``) or
  ``fit_shape(points)`` (``points``); ``one-sided``: the points and normals of the half of the
  surface that faces one random viewing direction per draw (:func:`one_sided_sample`);
  ``one-sided-free`` (``one-sided-points-free`` without normals): the same, and the free space
  a depth image from that direction shows (``free_points``, :func:`seen_free_space`; Poisson
  cannot use it and gets the one-sided points alone);
* ``old``: ``estimate_shape`` with its defaults (the single squared exponential that
  ``fit_shape`` used before), similarity only (skip with --no-old);
* ``poisson``: Open3D's screened Poisson from the same points and true face normals, its octree
  depth (4-8) picked per draw with the ground truth: the best similarity of the five, an
  *oracle* advantage no real user has; for ``points`` from Open3D's estimated normals (k
  nearest neighbours) in two orientations, no ground truth used (:func:`estimated_normals`:
  consistent over the tangent-plane graph, the global sign chosen so that most point away from
  the centroid; or each pointing away from the centroid), the better of the two also picked
  with the ground truth (``orient`` in ``results.json``).

Similarity is the paper's Fig. 6 measure on a ``--resolution``^3 grid over 1.2 times the size.
For the GP, P(inside) on the same grid is the posterior's own ``Phi(-mean / std)`` ("raw" columns)
mapped by a calibration (default ``FIT_SHAPE_CALIBRATION``: a
:class:`~torch_gpis.geometry.calibration.DistanceCalibration` of P and each cell's distance to
the nearest observed point, fitted with ``--tune`` runs on TUNE_MESHES and ``--fit-from``, never
on the reported MESHES). Printed: medians over the draws of the similarities, the Poisson
depth, the expected calibration error over the non-saturated cells (0.02 <= P <= 0.98, 10 bins;
calibrated per draw, calibrated with the draws' cells pooled, raw, and calibrated within 2 grid
cells of the true surface, "near"), the fraction of wrongly classified cells flagged uncertain
(P in [0.02, 0.98]; calibrated, calibrated with "wrong" taken from the mean's side as in the
similarity, raw) and the GP's wrong cells; times are seconds per draw (GP: fit
and conditioning, then mean and variance on the grid; Poisson: the chosen depth with its normal
estimation, and all candidates: five depths, times two orientations for ``points``); then the
calibrated reliability pooled over meshes and draws per mode and count, with the mistakes the GP
is sure of (P > 0.98 outside / P < 0.02 inside) and the ECE of those pooled cells. Writes
``results.json``, the grid fields ``fields.pt`` (for --recalibrate and --fit-from) and
``bench_poisson.png`` (similarity, calibration and pooled reliability diagrams) into --out.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import statistics
import time
from dataclasses import asdict
from functools import partial

import numpy as np
import torch
from torch.nn.utils.rnn import pad_sequence

from torch_gpis._masks import true_first
from torch_gpis._optional import pyplot
from torch_gpis.experiments._args import device as device_arg
from torch_gpis.geometry import grid_points, inside, similarity_from_inside
from torch_gpis.geometry.calibration import (
    FIT_SHAPE_CALIBRATION,
    MAPS_FILE,
    InsideCalibration,
    calibration_key,
    expected_calibration_error,
    fit_distance_calibration,
    flagged_wrong_fraction,
    inside_probability,
    load_calibration_maps,
    observation_distance,
    reliability,
)
from torch_gpis.geometry.mesh import load_pybullet_mesh, sample_mesh_surface
from torch_gpis.gp import kernels
from torch_gpis.gp.estimator import estimate_shape, fit_shape
from torch_gpis.gp.free_space import nearest_distance


def _rnd(*ids: int) -> list[str]:
    return [f"random_urdfs/{i:03d}/{i:03d}.obj" for i in ids]


MESHES = ["bunny", "duck", *_rnd(3, 4, 13, 21)]
# the calibration is fitted on these (--tune, then --fit-from) and reported on MESHES
TUNE_MESHES = _rnd(0, 6, 8, 10)
DEPTHS = (4, 5, 6, 7, 8)
#: observation modes: name -> (normals given to the GP, points from one viewing hemisphere only)
MODES = {
    "normals": (True, False),
    "points": (False, False),
    "one-sided": (True, True),
    "one-sided-points": (False, True),
    "one-sided-free": (True, True),
    "one-sided-points-free": (False, True),
}
#: the modes whose GP also gets the free space its view saw (:func:`seen_free_space`)
FREE_MODES = ("one-sided-free", "one-sided-points-free")
#: seen_free_space's depth image: pixel (and depth step) and padding around the object, and
#: the band of free points kept (distance to the nearest seen point), all relative to --size;
#: how many free points the GP gets per draw
FREE_PIXEL, FREE_PAD, FREE_BAND = 0.04, 0.3, (0.04, 0.4)
FREE_POINTS = 200


def _open3d():
    try:
        import open3d
    except ImportError as exc:  # optional benchmark dependency, not a runtime one
        raise SystemExit(
            "scripts/bench_poisson.py needs Open3D for the Poisson baseline: pip install open3d"
        ) from exc
    open3d.utility.set_verbosity_level(open3d.utility.VerbosityLevel.Error)
    return open3d


@contextlib.contextmanager
def _quiet_stderr():
    """Silence the C++ warnings of PoissonRecon (written straight to file descriptor 2)."""
    saved = os.dup(2)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def surface_band(truth: torch.Tensor, resolution: int, cells: int = 2) -> torch.Tensor:
    """Bool `(G,)`: cells within ``cells`` grid steps of the true surface (both sides).

    The ECE of all non-saturated cells mixes the surface region with the far field, where P
    stays near its prior value; this band separates the two.
    """
    t = truth.reshape((1, 1) + (resolution,) * 3).to(torch.get_default_dtype())
    k = 2 * cells + 1
    grow = torch.nn.functional.max_pool3d(t, k, stride=1, padding=cells)
    shrink = -torch.nn.functional.max_pool3d(-t, k, stride=1, padding=cells)
    return (grow != shrink).reshape(-1)


def gp_mean_variance(post, grid: torch.Tensor, low: float = 0.02, high: float = 0.98):
    """Mean and variance `(R, G)` on a shared grid; the variance only where P can be unsaturated.

    The posterior variance never exceeds the prior's ``k(x, x)``, so a cell with
    ``|mean| >= z sqrt(k(x, x))`` (``z = Phi^-1(high)``, ``-Phi^-1(low)``) has P outside
    ``[low, high]`` whatever its variance: it gets variance 0 (P = 1{mean < 0}). That changes no
    measure here (ECE and reliability use only non-saturated cells, the calibration keeps
    saturated cells saturated; flagged-wrong uses only the side and whether P is saturated) and
    skips most of the grid's triangular solves.
    """
    z = max(statistics.NormalDist().inv_cdf(high), -statistics.NormalDist().inv_cdf(low))
    mean = post.mean(grid)  # (R, G)
    sd = post.kernel.prior_variance(grid).unsqueeze(-1).sqrt()  # (R, 1)
    band = (mean.abs() < z * sd).any(0)  # cells where some draw may be non-saturated
    var = torch.zeros_like(mean)
    idx = band.nonzero().squeeze(-1)
    for i in range(0, len(idx), 4096):
        var[:, idx[i : i + 4096]] = post.mean_and_variance(grid[idx[i : i + 4096]])[1]
    return mean, var


def one_sided_sample(mesh, repeats: int, n: int, generator: torch.Generator):
    """``n`` surface points per draw whose outward normal faces a random viewing direction.

    One direction ``v`` per draw (uniform on the sphere); area-uniform surface points with
    ``normal . v > 0`` are kept: the half of the object a camera at ``v`` sees (self-occlusion
    not modelled). Returns points and normals `(repeats, n, 3)` and the directions
    `(repeats, 3)`.
    """
    v = torch.randn(repeats, 3, generator=generator)
    v = v / v.norm(dim=-1, keepdim=True)
    k = 4
    while True:
        pts, nrm = sample_mesh_surface([mesh] * repeats, k * n, generator=generator)
        seen = (nrm * v.unsqueeze(-2)).sum(-1) > 0
        if bool((seen.sum(-1) >= n).all()):
            break
        k *= 2
    idx = true_first(seen)[:, :n]
    take = idx.unsqueeze(-1).expand(-1, -1, 3)
    return torch.gather(pts, 1, take), torch.gather(nrm, 1, take), v


def add_sensor_noise(
    pts: torch.Tensor, nrm: torch.Tensor, point_std: float, normal_std: float, generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Points `(..., n, 3)` moved by N(0, point_std^2) per coordinate (in the points' unit) and
    unit normals perturbed by N(0, normal_std^2) per component, then renormalised: what a real
    sensor gives instead of exact surface samples. Both methods get the same noisy data."""
    if point_std > 0:
        pts = pts + point_std * torch.randn(pts.shape, generator=generator, dtype=pts.dtype)
    if normal_std > 0:
        nrm = nrm + normal_std * torch.randn(nrm.shape, generator=generator, dtype=nrm.dtype)
        nrm = nrm / nrm.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return pts, nrm


def told_noise(point_std: float, normal_std: float) -> dict:
    """``fit_shape``'s noise keywords for a user who knows the sensor's noise (--tell-noise).

    The points' noise is given rather than fitted (from surface points it is not identified:
    the likelihood explains it as shape; docs/experiments.md); the normals' is combined in
    variance with the default 0.1, which stands for the model's own mismatch, not a sensor's.
    """
    out = {"normal_std": math.hypot(0.1, normal_std)}
    if point_std > 0:
        out["point_std"] = point_std
    return out


def _view_frame(v: torch.Tensor) -> torch.Tensor:
    """A rotation `(3, 3)` whose last row is the unit direction ``v`` `(3,)`."""
    a = torch.tensor([1.0, 0.0, 0.0]) if abs(float(v[0])) < 0.9 else torch.tensor([0.0, 1.0, 0.0])
    e1 = torch.linalg.cross(v, a.to(v))
    e1 = e1 / e1.norm()
    return torch.stack([e1, torch.linalg.cross(v, e1), v])


def seen_free_space(mesh, v: torch.Tensor, seen: torch.Tensor, size: float, generator):
    """The free space an orthographic depth camera looking along ``-v`` sees of ``mesh``.

    The simulated sensor is a depth image of ``FREE_PIXEL`` pixels over the object's outline
    padded by ``FREE_PAD``, rendered from the mesh (a camera at ``v`` far away): every point in
    front of a pixel's first hit, or on a ray that misses, is free. What the GP gets is only
    what that image shows: ``FREE_POINTS`` free points drawn uniformly among those between
    ``FREE_BAND`` of the nearest seen point, each with the distance to the nearest place the
    image leaves possible for the object (at or behind a first hit: a lower bound of its
    distance to the surface) as ``free_distance``.

    Args:
        mesh: The watertight ``trimesh.Trimesh``.
        v: Viewing directions `(R, 3)` (unit, from the object towards the camera).
        seen: The view's surface points `(R, n, 3)` given to the GP.
        size: The object's size (the scale of the constants).
        generator: Draws the free points.

    Returns:
        Free points `(R, K, 3)`, their distance bounds `(R, K)` and mask `(R, K)` (draws with
        fewer candidates than ``K`` are padded).
    """
    import trimesh

    h = FREE_PIXEL * size
    out = []
    for r in range(v.shape[0]):
        rot = _view_frame(v[r].to(torch.float64))
        verts = torch.as_tensor(np.asarray(mesh.vertices), dtype=torch.float64) @ rot.T
        view = trimesh.Trimesh(verts.numpy(), np.asarray(mesh.faces), process=False)
        lo, hi = verts.min(0).values - FREE_PAD * size, verts.max(0).values + FREE_PAD * size
        axes = [
            torch.arange(float(lo[k]), float(hi[k]) + h, h, dtype=torch.float64) for k in range(3)
        ]
        cells = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)  # (X, Y, Z, 3)
        hit = inside(view, cells.reshape(-1, 3)).reshape(cells.shape[:-1])
        # the camera looks down -z from above: everything at or below a column's first hit
        # from the top is hidden (or the object); a column without a hit is free throughout
        z = torch.arange(cells.shape[2])
        top = torch.where(hit, z, -1).amax(-1, keepdim=True)  # (X, Y, 1)
        hidden = z <= top
        free = cells[~hidden] @ rot  # back to the object's frame
        blocked = cells[hidden] @ rot
        near = nearest_distance(free, seen[r].to(free))
        band = free[(near >= FREE_BAND[0] * size) & (near <= FREE_BAND[1] * size)]
        pick = torch.randperm(band.shape[0], generator=generator)[:FREE_POINTS]
        pts = band[pick]
        out.append((pts, nearest_distance(pts, blocked)))
    pts = pad_sequence([p for p, _ in out], batch_first=True)
    bound = pad_sequence([b for _, b in out], batch_first=True, padding_value=math.inf)
    mask = pad_sequence([torch.ones(len(p), dtype=torch.bool) for p, _ in out], batch_first=True)
    return pts, bound, mask


def estimated_normals(o3d, pts: np.ndarray) -> dict[str, np.ndarray]:
    """Open3D's normals of ``pts`` `(N, 3)` in two orientations, no ground truth used.

    ``"tangent"``: oriented consistently over the tangent-plane graph, the global sign chosen so
    that most normals point away from the centroid; ``"radial"``: each normal flipped to point
    away from the centroid (right for star-shaped objects, where the graph's propagation can
    flip whole regions across sharp edges or sparse gaps). Each `(N, 3)`.
    """
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    k = min(15, len(pts) - 1)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k))
    radial = np.asarray(pcd.normals).copy()
    out = pts - pts.mean(0)
    radial[(out * radial).sum(1) < 0] *= -1
    pcd.orient_normals_consistent_tangent_plane(min(10, k))
    tangent = np.asarray(pcd.normals).copy()
    if 2 * int(((out * tangent).sum(1) > 0).sum()) < len(pts):  # most point outward
        tangent = -tangent
    return {"tangent": tangent, "radial": radial}


def poisson_oracle(o3d, pts: np.ndarray, nrm: np.ndarray | None, grid32, truth: torch.Tensor):
    """Oracle screened Poisson of ``pts`` `(N, 3)`: the best similarity over the octree depths.

    With ``nrm`` `(N, 3)` from those normals; without, from both orientations of
    :func:`estimated_normals` (the better one is part of the oracle's choice). Returns the
    similarity, its depth, its orientation (``"true"``, ``"tangent"`` or ``"radial"``), its
    seconds (normal estimation included) and the seconds of all candidates together.
    """
    t0 = time.perf_counter()
    candidates = {"true": nrm} if nrm is not None else estimated_normals(o3d, pts)
    t_prep = time.perf_counter() - t0
    best = (-math.inf, None, None, 0.0)
    t_all = t_prep
    for orient, normals in candidates.items():
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        pcd.normals = o3d.utility.Vector3dVector(normals)
        for depth in DEPTHS:
            t0 = time.perf_counter()
            with _quiet_stderr():
                mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
                    pcd, depth=depth, n_threads=1
                )
            dt = time.perf_counter() - t0
            t_all += dt
            if len(mesh.triangles) == 0:
                sim = 0.0  # no surface: an empty estimate
            else:
                scene = o3d.t.geometry.RaycastingScene()
                scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
                occ = scene.compute_occupancy(grid32, nthreads=1, nsamples=3).numpy() > 0.5
                sim = float(similarity_from_inside(torch.from_numpy(occ).to(truth.device), truth))
            if sim > best[0]:
                best = (sim, depth, orient, dt + t_prep)
    return best[0], best[1], best[2], best[3], t_all


def sync(device: torch.device) -> None:
    """Wait for ``device``'s queued kernels, so that a wall clock reads their time."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _settings(args) -> dict:
    """``args`` as JSON-ready settings (the device as text)."""
    return {**vars(args), "device": str(args.device)}


def _short(name: str) -> str:
    short = os.path.splitext(os.path.basename(name))[0]
    return f"rnd{short}" if "random_urdfs" in name else short


def _key(mode: str, n: int) -> tuple[str, int]:
    # the free modes take their view's maps: maps fitted on free-space fields of the tuning
    # meshes calibrated worse, there (leave one mesh out) and on the reported meshes
    normals, one_sided = MODES[mode]
    return calibration_key(normals, n, one_sided)


def _load_calibration(path: str | None):
    """``(mode, n) -> calibration``: FIT_SHAPE_CALIBRATION's or those of a --fit-from run."""
    if path is None:
        # the identity where no map is fitted yet (a --tune run before the first --fit-from)
        return lambda mode, n: FIT_SHAPE_CALIBRATION.get(_key(mode, n), InsideCalibration())
    with open(path) as fh:
        cals = load_calibration_maps(fh.read())
    return lambda mode, n: cals[_key(mode, n)]


def _cells(dirs):
    """``{(mesh, n, mode): (P, truth, distance)}`` `(R, G)` of --out runs (the posterior's P)."""
    cells = {}
    for d in dirs:
        for key, f in torch.load(os.path.join(d, "fields.pt"), map_location="cpu").items():
            mesh, n, mode = key.split("/")
            if "dist" not in f:
                raise SystemExit(
                    f"{d}/fields.pt has no distances ({key}): rerun it with this script"
                )
            p = inside_probability(f["mean"], f["var"])
            cells[(mesh, int(n), mode)] = (p, f["truth"].expand(p.shape), f["dist"])
    return cells


def _fit_maps(cells) -> dict:
    """One :func:`fit_distance_calibration` per calibration key, on all its cells pooled."""
    groups = {}
    for (_, n, mode), cell in cells.items():
        groups.setdefault(_key(mode, n), []).append([c.reshape(-1) for c in cell])
    return {
        k: fit_distance_calibration(*(torch.cat([c[i] for c in v]) for i in (0, 2, 1)))
        for k, v in sorted(groups.items())
    }


def fit_from(args) -> None:
    """Fit the calibration maps on the grid fields of --fit-from runs; leave-one-mesh-out check.

    Writes ``calibration.json`` (for --calibration; copied to the package it becomes
    ``FIT_SHAPE_CALIBRATION``) into --out and prints, per calibration key, the ECE of each
    mesh's cells under the maps fitted on the other meshes (median over the draws). Keys the
    runs do not cover keep the maps of --calibration (default the package's), so a run of one
    view refits that view's maps alone.
    """
    torch.set_default_dtype(torch.float64)
    cells = _cells(args.fit_from)
    meshes = sorted({k[0] for k in cells})
    print(f"fitting on {len(meshes)} meshes: {' '.join(meshes)}")
    lomo = {}
    for m in meshes:
        maps = _fit_maps({k: v for k, v in cells.items() if k[0] != m})
        for (mesh, n, mode), (p, t, dist) in cells.items():
            if mesh == m and _key(mode, n) in maps:
                q = maps[_key(mode, n)].map(p, dist)
                ece = float(expected_calibration_error(q, t).median())
                lomo.setdefault((mode, n), []).append(ece)
    print("leave-one-mesh-out ECE (median over draws) per mode and count: max, mean, cells <= 0.05")
    for (mode, n), e in sorted(lomo.items()):
        ok = sum(x <= 0.05 for x in e)
        print(f"  {mode:10} {n:4d}: {max(e):.3f} {np.mean(e):.3f} {ok}/{len(e)}")
    maps = _fit_maps(cells)
    if args.calibration is None:
        base = FIT_SHAPE_CALIBRATION
    else:
        with open(args.calibration) as fh:
            base = load_calibration_maps(fh.read())
    kept = sorted(set(base) - set(maps))
    if kept:
        print(f"kept from {args.calibration or 'the package'}: {' '.join(map(str, kept))}")
    maps = dict(sorted({**{k: base[k] for k in kept}, **maps}.items()))
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "calibration.json"), "w") as fh:
        fh.write(maps_json(meshes, maps))
    print(f"wrote {os.path.join(args.out, 'calibration.json')}: the package's maps are this file,")
    print(f"  copied to torch_gpis/geometry/{MAPS_FILE}")


def maps_json(meshes, maps) -> str:
    """The ``calibration.json`` text of ``maps``: one line per map (diffs stay readable)."""
    lines = [f'  "{v}/{b}": {json.dumps(asdict(c))}' for (v, b), c in maps.items()]
    body = ",\n".join(lines)
    return f'{{\n "meshes": {json.dumps(meshes)},\n "calibration": {{\n{body}\n }}\n}}\n'


def calibrated_measures(mean, var, truth, near, cal, dist) -> dict:
    """The calibration entries of a results row: P(inside) of ``cal`` on the grid `(R, G)`.

    ``dist`` `(R, G)` is each cell's :func:`observation_distance` (for a DistanceCalibration).
    """
    prob = cal(mean, var, dist)
    rel = reliability(prob, truth)
    return {
        "ece": expected_calibration_error(prob, truth).tolist(),
        # the draws' cells together: the calibration over the draws, not of each draw alone
        "ece_pooled": expected_calibration_error(
            prob.reshape(1, -1), truth.expand(prob.shape).reshape(1, -1)
        ).tolist(),
        "ece_near": expected_calibration_error(prob, truth, near).tolist(),
        "flagged_wrong": flagged_wrong_fraction(prob, truth).tolist(),
        # wrong as the similarity counts it (mean < 0 inside), flagged by the calibrated P
        "flagged_wrong_mean": _flagged_by_mean(prob, mean, truth).tolist(),
        # mistakes the GP is sure of: claimed inside (P > .98) or outside (< .02)
        "sure_false_inside": ((prob > 0.98) & ~truth).sum(-1).tolist(),
        "sure_false_outside": ((prob < 0.02) & truth).sum(-1).tolist(),
        "rel_count": rel.count.sum(0).tolist(),
        "rel_conf_sum": (rel.confidence * rel.count).sum(0).tolist(),
        "rel_freq_sum": (rel.frequency * rel.count).sum(0).tolist(),
    }


def _flagged_by_mean(prob, mean, truth) -> torch.Tensor:
    """Of the cells the *mean* classifies wrongly, the fraction whose ``prob`` is in [.02, .98].

    A calibration with a second feature can move a sure cell across 1/2; this keeps the wrong
    cells those of the similarity.
    """
    wrong = (mean < 0) != truth
    flagged = wrong & (prob >= 0.02) & (prob <= 0.98)
    n = wrong.sum(-1)
    return torch.where(
        n > 0, flagged.sum(-1) / n.clamp_min(1), torch.ones_like(n, dtype=prob.dtype)
    )


def recalibrate(args, cals) -> None:
    """Redo the calibration entries of --out's results from its saved fields with ``cals``."""
    with open(os.path.join(args.out, "results.json")) as fh:
        saved = json.load(fh)
    fields = torch.load(os.path.join(args.out, "fields.pt"), map_location="cpu")
    rows = saved["rows"]
    for row in rows:
        f = fields[f"{row['mesh']}/{row['n']}/{row['mode']}"]
        cal = cals(row["mode"], row["n"])
        if "dist" not in f:
            raise SystemExit(f"{args.out}/fields.pt has no distances: rerun it with this script")
        row.update(calibrated_measures(f["mean"], f["var"], f["truth"], f["near"], cal, f["dist"]))
    args.counts = sorted({r["n"] for r in rows})
    print_rows(rows)
    print_reliability(rows, args.counts)
    saved["rows"] = rows
    with open(os.path.join(args.out, "results.json"), "w") as fh:
        json.dump(saved, fh, indent=1)
    plot(rows, args, os.path.join(args.out, "bench_poisson.png"))


HEAD = (
    f"{'mesh':8} {'N':>4} {'mode':9} {'sim GP':>6} {'old':>6} {'sim P':>6} {'depth':>5} "
    f"{'ECE':>5} {'pool':>5} {'raw':>5} {'near':>5} {'flag':>5} {'mean':>5} {'raw':>5} "
    f"{'wrong':>6}  "
    f"{'t fit':>6} {'t grid':>6} {'t P':>5} {'t P all':>7}"
)


def print_row(r) -> None:
    """One line of medians over the draws (see the module docs)."""

    def med(key):
        v = r.get(key)
        return math.nan if v is None or len(v) == 0 else float(np.median(v))

    print(
        f"{r['mesh']:8} {r['n']:4d} {r['mode']:9} "
        f"{med('sim_gp'):6.3f} {med('sim_old'):6.3f} {med('sim_poisson'):6.3f} "
        f"{med('depth'):5.0f} {med('ece'):5.3f} {med('ece_pooled'):5.3f} "
        f"{med('ece_raw'):5.3f} {med('ece_near'):5.3f} "
        f"{med('flagged_wrong'):5.2f} {med('flagged_wrong_mean'):5.2f} "
        f"{med('flagged_wrong_raw'):5.2f} "
        f"{int(med('wrong_cells')):6d}  {r['t_fit']:6.2f} {r['t_grid']:6.2f} "
        f"{r['t_poisson']:5.2f} {r['t_poisson_all']:7.2f}",
        flush=True,
    )


def print_rows(rows) -> None:
    """The table of :func:`print_row` lines."""
    print(HEAD)
    for r in rows:
        print_row(r)


def fit_options(kernel: str | None, fit_points: int | None) -> dict:
    """``fit_shape``'s keywords for --kernel and --fit-points (empty: its defaults)."""
    out: dict = {}
    if kernel is not None:
        cls = getattr(kernels, kernel, None)
        if not (isinstance(cls, type) and issubclass(cls, kernels.StationaryKernel)):
            raise SystemExit(f"--kernel: {kernel!r} is no kernel class of torch_gpis.gp.kernels")
        out["kernel_class"] = cls
    if fit_points is not None:
        if fit_points < 1:
            raise SystemExit(f"--fit-points must be positive, got {fit_points}")
        out["fit_points"] = fit_points
    return out


def time_fit(
    n: int,
    size: float,
    threads: int,
    repeats: int = 5,
    device: torch.device | None = None,
    options: dict | None = None,
) -> None:
    """Seconds of one ``fit_shape`` (and the old default) of ``n`` points with normals.

    Prints the wall-clock time and the process's CPU time (what the fit would take on idle
    cores: on shared cores the wall clock also counts the waits for them) with the load average
    of the run. With more than one thread the CPU time adds the threads up. The points are
    drawn on the CPU and fitted on ``device`` (default cpu); ``options`` are ``fit_shape``'s
    keywords (:func:`fit_options`).
    """
    options = options or {}
    device = torch.device("cpu") if device is None else device
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(threads)
    print(f"device {device}, float64")
    mesh = load_pybullet_mesh("bunny", size=size)
    pts, nrm = sample_mesh_surface([mesh], n, generator=torch.Generator().manual_seed(0))
    pts, nrm = pts[0].to(device), nrm[0].to(device)
    times = {}
    for name, fn in (("fit_shape", partial(fit_shape, **options)), ("old default", estimate_shape)):
        fn(pts, nrm)  # warm-up
        wall, cpu = [], []
        for _ in range(repeats):
            sync(device)
            t0, c0 = time.perf_counter(), time.process_time()
            fn(pts, nrm)
            sync(device)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        times[name] = statistics.median(wall)
        print(
            f"{name:12} {n} points with normals, {threads} thread(s): {times[name]:.2f} s wall, "
            f"{statistics.median(cpu):.2f} s CPU (medians of {repeats}; load average "
            f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)",
            flush=True,
        )
    print(f"ratio fit_shape / old default: {times['fit_shape'] / times['old default']:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--meshes", nargs="+", default=None, help="default: MESHES (TUNE_MESHES)")
    ap.add_argument("--counts", nargs="+", type=int, default=[25, 50, 100, 200, 400])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--modes",
        nargs="+",
        default=["normals", "points", "one-sided", "one-sided-free"],
        choices=list(MODES),
    )
    ap.add_argument("--size", type=float, default=0.1)
    ap.add_argument("--resolution", type=int, default=36)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="bench_poisson")
    ap.add_argument("--replot", action="store_true", help="only redraw --out's results.json")
    ap.add_argument(
        "--tune",
        action="store_true",
        help="fit the P(inside) calibration on --meshes (default TUNE_MESHES), GP only",
    )
    ap.add_argument(
        "--calibration",
        default=None,
        metavar="RESULTS_JSON",
        help="the calibration a --tune run wrote (default FIT_SHAPE_CALIBRATION)",
    )
    ap.add_argument(
        "--fit-from",
        nargs="+",
        default=None,
        metavar="DIR",
        help="fit the calibration maps on the fields.pt of these --tune runs (writes --out)",
    )
    ap.add_argument("--no-old", action="store_true", help="skip estimate_shape's defaults")
    ap.add_argument(
        "--recalibrate",
        action="store_true",
        help="redo the calibration measures of --out's run (its fields.pt) with --calibration",
    )
    ap.add_argument(
        "--time-fit",
        type=int,
        default=0,
        metavar="N",
        help="only time one fit of N bunny points with normals (new and old), --threads threads",
    )
    ap.add_argument("--threads", type=int, default=2, help="torch threads of --time-fit")
    ap.add_argument(
        "--kernel", default=None, help="fit_shape's kernel class (default: FIT_SHAPE_DEFAULTS)"
    )
    ap.add_argument(
        "--fit-points",
        type=int,
        default=None,
        help="observations of fit_shape's likelihood (default: FIT_SHAPE_DEFAULTS, 96 with "
        "normals, 48 without)",
    )
    ap.add_argument(
        "--point-noise",
        type=float,
        default=0.0,
        help="std of the points' noise per coordinate, relative to --size (default 0: exact)",
    )
    ap.add_argument(
        "--normal-noise",
        type=float,
        default=0.0,
        help="std per component of the unit normals' noise, renormalised (default 0: exact)",
    )
    ap.add_argument(
        "--tell-noise",
        action="store_true",
        help="give fit_shape the sensor's noise (point_std; normal_std combined with its 0.1) "
        "instead of fitting the points' noise",
    )
    ap.add_argument(
        "--device",
        type=device_arg,
        default=torch.device("cpu"),
        help="torch device of the GP (default cpu; Open3D runs on the cpu)",
    )
    args = ap.parse_args()
    dev = args.device
    if args.point_noise < 0 or args.normal_noise < 0:
        raise SystemExit("--point-noise and --normal-noise must be >= 0")
    options = fit_options(args.kernel, args.fit_points)
    if args.tell_noise:
        options.update(told_noise(args.point_noise * args.size, args.normal_noise))
    if args.time_fit:
        time_fit(args.time_fit, args.size, args.threads, device=dev, options=options)
        return
    if args.fit_from:
        fit_from(args)
        return
    if args.recalibrate:
        recalibrate(args, _load_calibration(args.calibration))
        return
    if args.replot:
        with open(os.path.join(args.out, "results.json")) as fh:
            rows = json.load(fh)["rows"]
        args.counts = sorted({r["n"] for r in rows})
        print_reliability(rows, args.counts)
        plot(rows, args, os.path.join(args.out, "bench_poisson.png"))
        return
    meshes = args.meshes or (TUNE_MESHES if args.tune else MESHES)
    o3d = None if args.tune else _open3d()
    cals = _load_calibration(args.calibration)
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    os.makedirs(args.out, exist_ok=True)
    noise = (args.point_noise * args.size, args.normal_noise)

    rows, fields = [], {}
    print(f"device {dev} (the GP; Open3D on cpu), float64, 1 thread")
    print(HEAD, flush=True)
    for name in meshes:
        mesh = load_pybullet_mesh(name, size=args.size)
        short = _short(name)
        half = 0.6 * args.size
        grid, _, _ = grid_points(-half, half, args.resolution, dim=3, device=dev)
        truth = inside(mesh, grid)
        near = surface_band(truth, args.resolution)
        grid32 = None if o3d is None else o3d.core.Tensor(grid.cpu().numpy().astype(np.float32))
        for n in args.counts:
            gen = torch.Generator().manual_seed(args.seed + n)
            both = sample_mesh_surface([mesh] * args.repeats, n, generator=gen)
            gen_noise = torch.Generator().manual_seed(args.seed + n + 31337)
            both = add_sensor_noise(*both, *noise, gen_noise)
            both = tuple(t.to(dev) for t in both)
            side = free_seen = None
            oracle = {}  # Poisson per (normals, one-sided): the free modes share the points
            for mode in args.modes:
                with_normals, one_sided = MODES[mode]
                if one_sided and side is None:
                    gen_side = torch.Generator().manual_seed(args.seed + n + 7919)
                    *side, views = one_sided_sample(mesh, args.repeats, n, gen_side)
                    side = add_sensor_noise(*side, *noise, gen_noise)
                    side = tuple(t.to(dev) for t in side)
                free = {}
                if mode in FREE_MODES:
                    if free_seen is None:
                        gen_free = torch.Generator().manual_seed(args.seed + n + 104729)
                        free_seen = seen_free_space(mesh, views, side[0].cpu(), args.size, gen_free)
                    fp, fd, fm = (t.to(dev) for t in free_seen)
                    free = {"free_points": fp, "free_distance": fd, "free_mask": fm}
                pts, nrm = side if one_sided else both
                nr = nrm if with_normals else None
                sync(dev)
                t0 = time.perf_counter()
                post = fit_shape(pts, nr, **options, **free)
                sync(dev)
                t_fit = (time.perf_counter() - t0) / args.repeats
                t0 = time.perf_counter()
                mean, var = gp_mean_variance(post, grid)
                sync(dev)
                t_grid = (time.perf_counter() - t0) / args.repeats
                key = f"{short}/{n}/{mode}"
                dist = observation_distance(pts, grid)
                field = {"mean": mean, "var": var, "truth": truth, "near": near, "dist": dist}
                fields[key] = {k: v.cpu() for k, v in field.items()}
                raw = inside_probability(mean, var)
                sim_gp = similarity_from_inside(mean < 0, truth)
                sim_old = None
                if not args.no_old:
                    old = estimate_shape(pts, nr, **free).posterior
                    sim_old = similarity_from_inside(old.mean(grid) < 0, truth)
                pois = []
                if o3d is not None and MODES[mode] in oracle:
                    pois = oracle[MODES[mode]]  # the same points (free space is the GP's alone)
                elif o3d is not None:
                    pois = oracle[MODES[mode]] = [
                        poisson_oracle(
                            o3d,
                            pts[r].cpu().numpy(),
                            nrm[r].cpu().numpy() if with_normals else None,
                            grid32,
                            truth,
                        )
                        for r in range(args.repeats)
                    ]
                sim_p = np.array([p[0] for p in pois]) if pois else np.full(1, np.nan)
                row = {
                    "mesh": short,
                    "n": n,
                    "mode": mode,
                    "normals": with_normals,
                    "sim_gp": sim_gp.tolist(),
                    "sim_old": None if sim_old is None else sim_old.tolist(),
                    "sim_poisson": sim_p.tolist(),
                    "depth": [p[1] for p in pois],
                    "orient": [p[2] for p in pois],
                    "ece_raw": expected_calibration_error(raw, truth).tolist(),
                    "flagged_wrong_raw": flagged_wrong_fraction(raw, truth).tolist(),
                    "wrong_cells": ((mean < 0) != truth).sum(-1).tolist(),
                    "t_fit": t_fit,
                    "t_grid": t_grid,
                    "t_poisson": float(np.median([p[3] for p in pois])) if pois else math.nan,
                    "t_poisson_all": float(np.median([p[4] for p in pois])) if pois else math.nan,
                }
                cal = cals(mode, n)
                row.update(calibrated_measures(mean, var, truth, near, cal, dist))
                rows.append(row)
                print_row(row)
        # after every mesh, so that an interrupted run keeps what it has
        torch.save(fields, os.path.join(args.out, "fields.pt"))
        with open(os.path.join(args.out, "results.json"), "w") as fh:
            json.dump({"args": _settings(args), "rows": rows}, fh, indent=1)
    print_reliability(rows, args.counts)
    fitted = {}
    torch.save(fields, os.path.join(args.out, "fields.pt"))
    with open(os.path.join(args.out, "results.json"), "w") as fh:
        out = {"args": _settings(args), "rows": rows}
        out["calibration"] = {k: asdict(c) for k, c in fitted.items()}
        json.dump(out, fh, indent=1)
    plot(rows, args, os.path.join(args.out, "bench_poisson.png"))


def print_reliability(rows, counts) -> None:
    """Reliability pooled over meshes and draws: per count, 'confidence>frequency' per bin.

    Ends each line with the ECE of all meshes' and draws' cells together (the calibration
    over the shapes, where the tables' ECE is each shape's own).
    """
    print(
        "\nreliability over all meshes and draws, per bin of P: mean P > fraction inside (cells);"
        " ECE of the cells pooled"
    )
    for mode in dict.fromkeys(r["mode"] for r in rows):
        for n in counts:
            sel = [r for r in rows if r["n"] == n and r["mode"] == mode]
            if not sel:
                continue
            cnt = np.sum([r["rel_count"] for r in sel], 0)
            conf = np.sum([r["rel_conf_sum"] for r in sel], 0)
            freq = np.sum([r["rel_freq_sum"] for r in sel], 0)
            cells = [
                f"{c / k:.2f}>{f / k:.2f}({int(k)})" if k > 0 else "-"
                for c, f, k in zip(conf, freq, cnt, strict=True)
            ]
            sure = ""
            if "sure_false_inside" in sel[0]:
                fi = int(np.sum([r["sure_false_inside"] for r in sel]))
                fo = int(np.sum([r["sure_false_outside"] for r in sel]))
                sure = f"  sure-wrong in/out {fi}/{fo}"
            ece = float(np.abs(conf - freq).sum() / max(cnt.sum(), 1))
            print(f"{mode:9} {n:4d}  " + " ".join(cells) + sure + f"  ECE {ece:.3f}")


def _count_axis(ax, counts) -> None:
    ax.set_xscale("log")
    ax.set_xticks(counts, [str(n) for n in counts])
    ax.minorticks_off()
    ax.set_xlabel("points")


STYLES = {
    "normals": "-",
    "points": "--",
    "one-sided": ":",
    "one-sided-points": "-.",
    "one-sided-free": (0, (5, 1)),
    "one-sided-points-free": (0, (3, 1, 1, 1, 1, 1)),
}


def plot(rows, args, path: str) -> None:
    """Similarity per mesh, ECE and flagged-wrong per count, reliability pooled over meshes."""
    plt = pyplot()
    meshes = list(dict.fromkeys(r["mesh"] for r in rows))
    modes = list(dict.fromkeys(r["mode"] for r in rows))
    ncol = max(len(meshes), 2 + len(modes))
    fig, axes = plt.subplots(2, ncol, figsize=(3.6 * ncol, 7), squeeze=False)
    for j, m in enumerate(meshes):
        ax = axes[0, j]
        for mode in modes:
            sel = [r for r in rows if r["mesh"] == m and r["mode"] == mode]
            ns = [r["n"] for r in sel]
            gp = [np.median(r["sim_gp"]) for r in sel]
            ax.plot(
                ns, gp, color="C0", linestyle=STYLES[mode], marker="o", label=f"fit_shape, {mode}"
            )
            po = [np.median(r["sim_poisson"]) for r in sel]
            ax.plot(
                ns,
                po,
                color="C3",
                linestyle=STYLES[mode],
                marker="s",
                label=f"oracle Poisson, {mode}",
            )
        _count_axis(ax, args.counts)
        ax.set_title(m)
        lows = [np.nanmin([np.median(r["sim_gp"]), np.median(r["sim_poisson"])]) for r in rows]
        ax.set_ylim(max(-1.0, min(0.0, min(lows) - 0.05)), 1)  # below -1: off the plot
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("similarity (median)")
    axes[0, 0].legend(fontsize=6)
    for j in range(len(meshes), ncol):
        axes[0, j].axis("off")
    for k, (key, label) in enumerate(
        (("ece", "ECE, 0.02 <= P <= 0.98"), ("flagged_wrong", "wrong cells flagged uncertain"))
    ):
        ax = axes[1, k]
        for i, m in enumerate(meshes):
            for mode in modes:
                sel = [r for r in rows if r["mesh"] == m and r["mode"] == mode]
                ys = [np.median(r[key]) for r in sel]
                ns = [r["n"] for r in sel]
                ax.plot(
                    ns, ys, color=f"C{i}", linestyle=STYLES[mode], marker="o", label=f"{m}, {mode}"
                )
        _count_axis(ax, args.counts)
        ax.set_title(label)
        ax.grid(alpha=0.3)
    axes[1, 0].axhline(0.05, color="k", lw=0.8)
    axes[1, 1].axhline(0.9, color="k", lw=0.8)
    axes[1, 0].legend(fontsize=5)
    for k, mode in enumerate(modes, start=2):
        ax = axes[1, k]
        ax.plot([0, 1], [0, 1], "k", lw=0.8)
        for i, n in enumerate(args.counts):
            sel = [r for r in rows if r["n"] == n and r["mode"] == mode]
            if not sel:
                continue
            cnt = np.sum([r["rel_count"] for r in sel], 0)
            conf = np.sum([r["rel_conf_sum"] for r in sel], 0)
            freq = np.sum([r["rel_freq_sum"] for r in sel], 0)
            ok = cnt > 0
            ax.plot(conf[ok] / cnt[ok], freq[ok] / cnt[ok], f"C{i}", marker="o", label=f"{n}")
        ax.set_title(f"reliability, {mode} (all meshes)")
        ax.set_xlabel("P(inside)")
        ax.set_ylabel("fraction inside")
        ax.legend(fontsize=7, title="points")
        ax.grid(alpha=0.3)
    for j in range(2 + len(modes), ncol):  # more meshes than bottom panels
        axes[1, j].axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
