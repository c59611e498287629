"""scripts/bench_poisson.py: the --kernel and --fit-points variants reach fit_shape."""

from __future__ import annotations

import pytest
import torch

from tests.helpers import gen, load_script
from torch_gpis.gp.estimator import FIT_SHAPE_DEFAULTS, estimate_shape, fit_shape
from torch_gpis.gp.kernels import SquaredExponential, TwoScaleMatern52


def test_fit_options_name_a_kernel_and_a_subset_that_fit_shape_takes():
    mod = load_script("bench_poisson")
    assert mod.fit_options(None, None) == {}
    opts = mod.fit_options("SquaredExponential", 24)
    assert opts == {"kernel_class": SquaredExponential, "fit_points": 24}
    u = torch.randn(40, 3, generator=gen(2), dtype=torch.float64)
    p = u / u.norm(dim=-1, keepdim=True)
    q = torch.randn(6, 3, generator=gen(3), dtype=torch.float64)
    post = fit_shape(p, p, steps=3, **opts)
    assert type(post.kernel) is SquaredExponential
    ref = estimate_shape(p, p, steps=3, **{**FIT_SHAPE_DEFAULTS[True], **opts}).posterior
    assert torch.equal(post.mean(q), ref.mean(q))
    assert type(fit_shape(p, p, steps=3, **mod.fit_options(None, 24)).kernel) is TwoScaleMatern52
    for kernel, n in (("NoSuchKernel", None), ("Constraint", None), (None, 0)):
        with pytest.raises(SystemExit, match="--kernel|--fit-points"):
            mod.fit_options(kernel, n)


def test_seen_free_space_is_what_an_orthographic_depth_image_shows_of_a_ball():
    """Viewed from +z, a ball of radius 5 cm: every free point is outside the ball and seen
    (above its upper half or beside its outline), in the band of the seen points, and its
    bound is at most its distance to the ball (plus two pixels: the image is a grid)."""
    import trimesh

    mod = load_script("bench_poisson")
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    v = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    u = torch.randn(2, 80, 3, generator=gen(1), dtype=torch.float64)
    u = u / u.norm(dim=-1, keepdim=True)
    seen = 0.05 * torch.where((u * v[:, None]).sum(-1, keepdim=True) < 0, -u, u)
    pts, bound, mask = mod.seen_free_space(ball, v, seen, 0.1, gen(2))
    assert pts.shape == (2, mod.FREE_POINTS, 3) and bool(mask.all())
    h = mod.FREE_PIXEL * 0.1
    for r in range(2):
        p = pts[r]
        depth = (p * v[r]).sum(-1)  # towards the camera
        across = (p - depth[:, None] * v[r]).norm(dim=-1)
        assert bool(((across > 0.05 - h) | (depth > 0)).all())  # seen
        dist = p.norm(dim=-1) - 0.05
        assert bool((dist > 0).all())  # outside
        assert bool((bound[r] > 0).all()) and bool((bound[r] <= dist + 2 * h).all())
        near = torch.cdist(p, seen[r]).min(-1).values
        lo, hi = mod.FREE_BAND
        assert bool((near >= lo * 0.1 - 1e-12).all()) and bool((near <= hi * 0.1 + 1e-12).all())
        # beside the outline at the ball's depth and behind it: the image shows those free too
        assert bool(((across > 0.05) & (depth < 0)).any())


def test_fit_from_refits_the_views_it_has_and_keeps_the_package_maps_of_the_others(tmp_path):
    import argparse
    import json

    from torch_gpis.geometry.calibration import (
        FIT_SHAPE_CALIBRATION,
        MAPS_FILE,
        load_calibration_maps,
    )
    from torch_gpis.geometry.calibration import __file__ as calibration_file

    mod = load_script("bench_poisson")
    # the package file is what maps_json writes of the package's maps, byte for byte
    with open(calibration_file.replace("calibration.py", MAPS_FILE)) as fh:
        text = fh.read()
    meshes = json.loads(text)["meshes"]
    assert mod.maps_json(meshes, dict(sorted(FIT_SHAPE_CALIBRATION.items()))) == text
    # one run of one view at 200 points (free space; its maps are one-sided's): only that key
    g = gen(3)
    mean = torch.randn(3, 600, generator=g, dtype=torch.float64)
    field = {"mean": mean, "var": torch.rand(3, 600, generator=g, dtype=torch.float64) + 0.1,
             "truth": mean + 0.5 * torch.randn(3, 600, generator=g, dtype=torch.float64) < 0,
             "dist": torch.rand(3, 600, generator=g, dtype=torch.float64)}  # fmt: skip
    field["near"] = field["truth"]
    for name in ("rndA", "rndB"):
        run = tmp_path / name
        run.mkdir()
        torch.save({f"{name}/200/one-sided-free": field}, run / "fields.pt")
    args = argparse.Namespace(
        fit_from=[str(tmp_path / "rndA"), str(tmp_path / "rndB")],
        out=str(tmp_path / "out"),
        calibration=None,
    )
    dtype = torch.get_default_dtype()
    try:
        mod.fit_from(args)  # the script's entry point sets the default dtype to float64
    finally:
        torch.set_default_dtype(dtype)
    maps = load_calibration_maps((tmp_path / "out" / "calibration.json").read_text())
    assert set(maps) == set(FIT_SHAPE_CALIBRATION)
    for key, cal in FIT_SHAPE_CALIBRATION.items():
        assert (maps[key] == cal) == (key != ("one-sided", 141))  # refitted: one-sided/141


def test_sensor_noise_has_the_asked_spread_keeps_unit_normals_and_none_is_exact():
    mod = load_script("bench_poisson")
    u = torch.randn(4, 2000, 3, generator=gen(5), dtype=torch.float64)
    n = u / u.norm(dim=-1, keepdim=True)
    p = 0.05 * n
    same = mod.add_sensor_noise(p, n, 0.0, 0.0, gen(6))
    assert torch.equal(same[0], p) and torch.equal(same[1], n)
    q, m = mod.add_sensor_noise(p, n, 1e-3, 0.1, gen(6))
    assert float((q - p).std()) == pytest.approx(1e-3, rel=0.05)
    torch.testing.assert_close(m.norm(dim=-1), torch.ones(4, 2000, dtype=torch.float64))
    # the angle is about the tangential noise's length (Rayleigh): 0.1 sqrt(pi / 2) on average
    angle = torch.arccos((m * n).sum(-1).clamp(-1, 1))
    assert float(angle.mean()) == pytest.approx(0.1 * (torch.pi / 2) ** 0.5, rel=0.1)


def test_told_noise_gives_fit_shape_the_sensor_noise_it_then_keeps():
    mod = load_script("bench_poisson")
    assert mod.told_noise(0.0, 0.0) == {"normal_std": pytest.approx(0.1)}
    kw = mod.told_noise(2e-3, 0.3)
    assert kw["point_std"] == 2e-3 and kw["normal_std"] == pytest.approx((0.01 + 0.09) ** 0.5)
    u = torch.randn(40, 3, generator=gen(7), dtype=torch.float64)
    p = 0.05 * u / u.norm(dim=-1, keepdim=True)
    fit = estimate_shape(p, None, steps=3, **{**FIT_SHAPE_DEFAULTS[False], **kw})
    # the given noise, combined in variance with fit_shape's floor from points only
    floor = FIT_SHAPE_DEFAULTS[False]["config"].min_point_std * fit.scale
    torch.testing.assert_close(fit.point_std, torch.hypot(torch.tensor(2e-3).double(), floor))
