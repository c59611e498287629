"""fit_shape / estimate_shape and the ellipsoid prior mean."""

import pytest
import torch

from tests.helpers import TOL, autograd_grad_hess, gen
from torch_gpis import fit_shape
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.gp.estimator import FIT_SHAPE_DEFAULTS, EstimatorConfig, estimate_shape
from torch_gpis.gp.prior_mean import EllipsoidMean, fit_ellipsoid
from torch_gpis.shapes import Sphere


def _ellipsoid_points(n: int, dtype=torch.float64, seed: int = 1):
    """Points and (approximate, unit) normals on an ellipsoid with half-axes 1, 0.7, 0.5."""
    u = torch.randn(n, 3, generator=gen(seed), dtype=dtype)
    u = u / u.norm(dim=-1, keepdim=True)
    axes = torch.tensor([1.0, 0.7, 0.5], dtype=dtype)
    nrm = u / axes
    return u * axes, nrm / nrm.norm(dim=-1, keepdim=True)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_ellipsoid_mean_derivatives_match_autograd(dtype):
    pts, _ = _ellipsoid_points(40, dtype)
    pts = torch.stack([pts, 0.5 * pts + 0.1])  # batch of 2
    mask = torch.ones(2, 40, dtype=torch.bool)
    prior = fit_ellipsoid(pts, mask, torch.tensor([0.3, 0.2], dtype=dtype))
    x = torch.randn(2, 7, 3, generator=gen(3), dtype=dtype)
    f, g, h = prior.mean_grad_hess(x)
    f_ref, g_ref, h_ref = autograd_grad_hess(prior.mean, x)
    tol = TOL[dtype] if dtype == torch.float64 else {"atol": 1e-4, "rtol": 1e-3}
    torch.testing.assert_close(f, f_ref, **tol)
    torch.testing.assert_close(g, g_ref, **tol)
    torch.testing.assert_close(h, h_ref, **tol)
    # bounded: towards -1 inside (tanh(-2) at these centres), +1 far away
    c = prior.center.unsqueeze(-2)
    assert bool((prior.mean(c) < -0.9).all())
    assert bool((prior.mean(c + 50.0) > 0.99).all())


def test_ellipsoid_of_sphere_points_is_the_sphere():
    sph = Sphere(torch.zeros(3, dtype=torch.float64), 0.04)
    pts, nrm = sph.sample_surface(4000, generator=gen(0))
    prior = fit_ellipsoid(pts, torch.ones(4000, dtype=torch.bool), torch.tensor(0.01).double())
    # surface points lie on the prior's zero set to within the sampling error of the moments
    assert float(prior.mean(pts).abs().max()) < 0.15
    assert isinstance(prior, EllipsoidMean)


def test_same_answer_up_to_scale():
    """Metres vs units: the potential at scaled queries is the same number."""
    p, n = _ellipsoid_points(60)
    q = torch.randn(25, 3, generator=gen(4), dtype=torch.float64)
    shift = torch.tensor([0.5, -0.2, 0.1], dtype=torch.float64)
    for remedy in ("ellipsoid", "pseudo"):
        a = fit_shape(p, n, remedy=remedy, steps=15)
        b = fit_shape(0.05 * p + shift, n, remedy=remedy, steps=15)
        torch.testing.assert_close(b.mean(0.05 * q + shift), a.mean(q), atol=1e-8, rtol=1e-6)
    fa, fb = estimate_shape(p, n, steps=15), estimate_shape(0.05 * p, n, steps=15)
    torch.testing.assert_close(fb.length_scale, 0.05 * fa.length_scale)
    torch.testing.assert_close(fb.normal_scale, fa.normal_scale / 0.05)


def test_constant_bias_is_hollow_and_the_ellipsoid_prior_keeps_it_solid():
    """A 5 cm ball with a length scale a fifth of its radius: the remedy decides the inside."""
    sph = Sphere(torch.zeros(3, dtype=torch.float64), 0.05)
    p, n = sph.sample_surface(200, generator=gen(1))
    u = torch.randn(300, 3, generator=gen(2), dtype=torch.float64)
    u = u / u.norm(dim=-1, keepdim=True)
    inner = 0.05 * torch.cat([0.3 * u, 0.5 * u, torch.zeros(1, 3, dtype=torch.float64)])
    f = {
        r: estimate_shape(p, n, remedy=r, steps=0, length_scale=0.2).posterior.mean
        for r in ("none", "pseudo", "ellipsoid")
    }
    assert float((f["none"](inner) < 0).double().mean()) == 0.0  # a hollow shell
    assert float(f["pseudo"](torch.zeros(1, 3, dtype=torch.float64))) < 0  # only the centroid
    assert float((f["pseudo"](inner) < 0).double().mean()) < 0.2
    assert bool((f["ellipsoid"](inner) < 0).all())
    # and the remedy does not move the surface: 2 mm outside positive, far away positive
    for r in ("none", "ellipsoid"):
        assert bool((f[r](p + 0.002 * n) > 0).all())
        assert bool((f[r](0.075 * u) > 0).all())


def test_batched_equals_loop_and_mask_equals_unpadded():
    p1, n1 = _ellipsoid_points(30, seed=1)
    p2, n2 = _ellipsoid_points(30, seed=2)
    p2, n2 = 0.5 * p2, n2
    q = torch.randn(10, 3, generator=gen(5), dtype=torch.float64)
    kw = {"steps": 10, "fit_points": 24}
    pts, nrm = torch.stack([p1, p2]), torch.stack([n1, n2])
    batched = fit_shape(pts, nrm, **kw).mean(q.expand(2, -1, -1))
    loop = torch.stack([fit_shape(p1, n1, **kw).mean(q), fit_shape(p2, n2, **kw).mean(q)])
    torch.testing.assert_close(batched, loop, atol=1e-8, rtol=1e-6)
    # member 1 padded with 6 junk rows (NaN) behind a mask
    junk = torch.full((6, 3), float("nan"), dtype=torch.float64)
    pad_p = torch.stack([torch.cat([p1[:24], junk]), p2[:30]])
    pad_n = torch.stack([torch.cat([n1[:24], junk]), n2[:30]])
    mask = torch.ones(2, 30, dtype=torch.bool)
    mask[0, 24:] = False
    padded = fit_shape(pad_p, pad_n, mask=mask, **kw).mean(q.expand(2, -1, -1))
    torch.testing.assert_close(padded[0], fit_shape(p1[:24], n1[:24], **kw).mean(q))


def test_points_only_and_float32():
    p, n = _ellipsoid_points(50)
    q = torch.cat([torch.zeros(1, 3, dtype=torch.float64), 2.0 * p[:5]])
    f64 = fit_shape(p, None, steps=20).mean(q)
    assert float(f64[0]) < 0 and bool((f64[1:] > 0).all())
    f32 = fit_shape(p.float(), n.float(), steps=20)
    f64n = fit_shape(p, n, steps=20)
    assert f32.mean(q.float()).dtype == torch.float32
    torch.testing.assert_close(f32.mean(q.float()).double(), f64n.mean(q), atol=2e-3, rtol=1e-3)


def test_points_only_fit_of_a_box_is_neither_swollen_nor_hollow():
    """Without normals the length scale is capped (half the RMS radius): a smooth residual
    fitted to the all-zero surface values would swell far beyond a flat box's faces."""
    from torch_gpis.geometry import grid_points, inside, similarity_from_inside
    from torch_gpis.shapes import Box

    box = Box(torch.zeros(2, 3, dtype=torch.float64),
              torch.tensor([0.06, 0.03, 0.02], dtype=torch.float64).expand(2, 3))  # fmt: skip
    p, _ = box.sample_surface(150, generator=torch.Generator().manual_seed(3))
    fit = estimate_shape(p, None, point_std=1e-3)
    assert torch.allclose(fit.length_scale, 0.5 * fit.scale)
    grid, _, _ = grid_points(-0.08, 0.08, 24, dim=3, dtype=torch.float64)
    grid = grid.expand(2, -1, -1)
    sim = similarity_from_inside(inside(fit.posterior, grid), box.signed_distance(grid) < 0)
    assert bool((sim > 0.7).all()), sim


def test_bad_input_names_the_argument():
    p, n = _ellipsoid_points(10)
    with pytest.raises(ValueError, match="remedy"):
        fit_shape(p, n, remedy="magic")
    with pytest.raises(ShapeError, match="normals"):
        fit_shape(p, n[:5])
    with pytest.raises(ShapeError, match="mask"):
        fit_shape(p, n, mask=torch.ones(9, dtype=torch.bool))
    with pytest.raises(InputDataError, match="points"):
        fit_shape(p[:1], n[:1])
    with pytest.raises(InputDataError, match="noise"):
        fit_shape(p, n, point_std=-1.0)


def test_config_bounds_the_points_only_length_scale_and_fits_report_convergence():
    p, _ = _ellipsoid_points(40)
    default = estimate_shape(p, None)
    tight = estimate_shape(p, None, config=EstimatorConfig(points_only_max_length_scale=0.3))
    # without normals the likelihood runs to the bound: the config's bound is the length scale
    assert float(default.length_scale / default.scale) > 0.45
    assert 0.25 < float(tight.length_scale / tight.scale) <= 0.3
    for fit in (default, tight):
        assert len(fit.iterations) == len(fit.converged) == 2  # two fits with the ellipsoid
        assert sum(fit.iterations) == len(fit.history)
        assert all(0 < i <= 60 for i in fit.iterations)
        # a fit stops early only on its tolerance; one that did not converge ran to the cap
        assert all(c or i == 60 for c, i in zip(fit.converged, fit.iterations, strict=True))
        assert all(c for c, i in zip(fit.converged, fit.iterations, strict=True) if i < 60)
    one = estimate_shape(p, None, remedy="none", steps=7)
    assert len(one.iterations) == 1 and one.iterations[0] <= 7


def test_fit_shape_defaults_and_estimate_shape_unchanged():
    """fit_shape takes the two-scale kernel (a short Matérn 5/2) with normals and Matern 5/2
    without; estimate_shape keeps its single squared exponential, and an explicit keyword
    overrides the defaults."""
    from torch_gpis.gp.kernels import Matern52, SquaredExponential, TwoScaleMatern52

    p, n = _ellipsoid_points(30)
    kw = {"steps": 5, "fit_points": 24}
    assert type(fit_shape(p, n, **kw).kernel) is TwoScaleMatern52
    assert type(fit_shape(p, None, **kw).kernel) is Matern52
    assert type(estimate_shape(p, n, **kw).posterior.kernel) is SquaredExponential
    post = fit_shape(p, n, kernel_class=SquaredExponential, **kw)
    assert type(post.kernel) is SquaredExponential
    # the two-scale fit keeps its fitted ratio and weight in the caller's coordinates
    fit = estimate_shape(0.05 * p, n, **FIT_SHAPE_DEFAULTS[True], **kw)
    unit = estimate_shape(p, n, **FIT_SHAPE_DEFAULTS[True], **kw)
    k, ku = fit.posterior.kernel, unit.posterior.kernel
    torch.testing.assert_close(k.short_ratio, ku.short_ratio)
    torch.testing.assert_close(k.length_scale, 0.05 * ku.length_scale)
    q = torch.randn(8, 3, generator=gen(9), dtype=torch.float64)
    torch.testing.assert_close(
        fit.posterior.mean(0.05 * q), unit.posterior.mean(q), atol=1e-8, rtol=1e-6
    )


def test_fit_shape_with_normals_fits_on_up_to_96_observations():
    """With normals the likelihood sees 96 of the observations (the single scale's 48 fit a
    one-sided view worse), unless the caller names another count."""
    p, n = _ellipsoid_points(120)
    defaults = {**FIT_SHAPE_DEFAULTS[True], "steps": 3}
    q = torch.randn(8, 3, generator=gen(9), dtype=torch.float64)
    ref = estimate_shape(p, n, **defaults).posterior.mean(q)
    cfg = FIT_SHAPE_DEFAULTS[True]["config"]
    named = {**defaults, "fit_points": 96}
    torch.testing.assert_close(estimate_shape(p, n, **named).posterior.mean(q), ref, rtol=0, atol=0)
    assert not torch.equal(
        estimate_shape(p, n, **{**named, "fit_points": 48}).posterior.mean(q), ref
    )
    assert cfg.fit_points == 96 and EstimatorConfig().fit_points == 48
    torch.testing.assert_close(fit_shape(p, n, steps=3).mean(q), ref, rtol=0, atol=0)


def test_fit_shape_bounds_the_length_scale_of_normals_from_one_side():
    """Normals from one side (their mean far from zero) get the points-only bound of half the
    RMS radius; all round nothing changes; a batch of both kinds equals the loop."""
    from dataclasses import replace

    from torch_gpis.gp.estimator import _one_sided

    p, n = _ellipsoid_points(400)
    up = n[:, 2] > 0
    p1, n1 = p[up][:80], n[up][:80]  # the half a camera above sees
    pa, na = p[:80], n[:80]
    cfg = FIT_SHAPE_DEFAULTS[True]["config"]
    off = replace(cfg, one_sided_max_length_scale=None)
    kw = {"kernel_class": FIT_SHAPE_DEFAULTS[True]["kernel_class"], "steps": 10}
    assert _one_sided(torch.stack([n1, na]), torch.ones(2, 80, dtype=torch.bool), cfg).tolist() == [
        True,
        False,
    ]
    one = estimate_shape(p1, n1, config=cfg, **kw)
    assert float(one.length_scale / one.scale) <= 0.5 + 1e-9
    free = estimate_shape(p1, n1, config=off, steps=60, kernel_class=kw["kernel_class"])
    assert float(free.length_scale / free.scale) > 0.6  # unbounded it runs long (the reason)
    q = torch.randn(20, 3, generator=gen(9), dtype=torch.float64)
    around = estimate_shape(pa, na, config=cfg, **kw)
    assert torch.equal(
        around.posterior.mean(q), estimate_shape(pa, na, config=off, **kw).posterior.mean(q)
    )
    both = estimate_shape(torch.stack([p1, pa]), torch.stack([n1, na]), config=cfg, **kw)
    assert len(both.iterations) == 4  # fitted both ways
    got = both.posterior.mean(q.expand(2, -1, -1))
    torch.testing.assert_close(got[0], one.posterior.mean(q))
    torch.testing.assert_close(got[1], around.posterior.mean(q))
    # estimate_shape's own default (the episodes' camera GP) has no such bound
    assert EstimatorConfig().one_sided_max_length_scale is None


def test_points_only_noise_floor_and_the_prior_slope_keep_noisy_dense_points_solid():
    """Noisy surface points (a 4 cm ball, 1.2 mm noise, 400 points): the fitted noise would run
    to nothing and the fit interpolate the noise as shape; fit_shape's floor (2 % of the RMS
    radius) and the ellipsoid's slope in the value noise keep the estimate close to the ball."""
    from torch_gpis.geometry import grid_points, similarity_from_inside
    from torch_gpis.gp.fit import FitConfig

    g = torch.Generator().manual_seed(11)
    u = torch.randn(2, 400, 3, generator=g, dtype=torch.float64)
    p = 0.04 * u / u.norm(dim=-1, keepdim=True)
    p = p + 1.2e-3 * torch.randn(p.shape, generator=g, dtype=torch.float64)
    grid, _, _ = grid_points(-0.05, 0.05, 24, dim=3, dtype=torch.float64)
    truth = grid.norm(dim=-1) < 0.04

    def sim(fit):
        return similarity_from_inside(fit.posterior.mean(grid.expand(2, -1, -1)) < 0, truth)

    default = estimate_shape(p, None, **FIT_SHAPE_DEFAULTS[False])
    floor = FIT_SHAPE_DEFAULTS[False]["config"].min_point_std
    assert floor == 0.02 and bool((default.point_std >= floor * default.scale - 1e-12).all())
    bare = estimate_shape(
        p, None, kernel_class=FIT_SHAPE_DEFAULTS[False]["kernel_class"]
    )  # the fitter's own tiny floor
    assert bool((bare.point_std < 0.2 * floor * bare.scale).all())  # the noise is not seen
    s_default, s_bare = sim(default), sim(bare)
    assert bool((s_default > s_bare + 0.05).all()), (s_default, s_bare)
    # the value noise of a location noise uses the steeper of the kernel's and the prior's slope
    tau = default.posterior.prior_mean.tau
    c = torch.maximum(default.normal_scale, 1.0 / tau)
    expect = (c * default.point_std).square() + FitConfig().min_value_noise
    torch.testing.assert_close(
        default.posterior.blocks[0].value_noise, expect[:, None].expand(2, 400)
    )
