import math

import pytest
import torch

from tests.helpers import randn
from torch_gpis import GPIS, SquaredExponential, fit_hyperparameters
from torch_gpis.errors import InputDataError
from torch_gpis.gp.constraints import Interval, Positive
from torch_gpis.gp.fit import FitConfig, mean_slope, normal_scale
from torch_gpis.gp.kernels import TwoScaleSquaredExponential

LOG = {"length_scale_constraint": Positive(log=True), "variance_constraint": Positive(log=True)}


def sample_prior(x, ls, s2, noise, seed):
    """Exact joint sample of f at x from GP(1, SE(ls, s2)) plus value noise."""
    K = SquaredExponential(ls, s2)(x, x) + noise * torch.eye(x.shape[-2], dtype=x.dtype)
    z = torch.randn(*x.shape[:-1], generator=torch.Generator().manual_seed(seed), dtype=x.dtype)
    return 1.0 + (torch.linalg.cholesky(K) @ z.unsqueeze(-1)).squeeze(-1)


def test_fit_recovers_length_scale_batched():
    """Data drawn from the prior with l = 0.3 and l = 0.8: each batch member finds its own l."""
    x = torch.rand(2, 150, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 3
    ls_true = torch.tensor([0.3, 0.8], dtype=torch.float64)
    y = torch.stack([sample_prior(x[i], float(ls_true[i]), 1.0, 1e-4, seed=i) for i in range(2)])
    # start: value-noise variance (c ps)^2 = 1e-2 with the slope c of l = 0.5, s2 = 0.5
    c0 = mean_slope(2) * math.sqrt(0.5) / 0.5
    res = fit_hyperparameters(
        x,
        values=y,
        kernel=SquaredExponential(0.5, 0.5, **LOG),
        point_std=0.1 / c0,
        config=FitConfig(max_iterations=80, lr=0.1),
    )
    assert res.length_scale.shape == (2,)
    torch.testing.assert_close(res.length_scale, ls_true, rtol=0.2, atol=0)
    assert res.history[-1] < res.history[0]
    assert res.iterations == len(res.history) <= 80
    assert float(res.point_noise.max()) < 1e-2
    # the fitted posterior is the GP with those hyperparameters
    ref = GPIS(SquaredExponential(res.length_scale, res.variance)).condition(
        x, values=y, point_noise=res.point_noise.unsqueeze(-1)
    )
    xq = randn(2, 5, 2, seed=3).abs()
    torch.testing.assert_close(res.posterior.mean(xq), ref.mean(xq))
    # the slope is tied: c = m_d sqrt(s2) / l
    torch.testing.assert_close(
        res.normal_scale, mean_slope(2) * res.variance.sqrt() / res.length_scale
    )
    torch.testing.assert_close(res.normal_scale, normal_scale(res.kernel, 2))


def objective(res, normals, d):
    """What the fitter maximises: the likelihood plus the Jacobian of the unit normals."""
    n_grad = d * normals.shape[-2]
    return float(res.posterior.log_marginal_likelihood() + n_grad * res.normal_scale.log())


def test_fit_with_normals_increases_likelihood_and_stops_on_its_tolerance():
    pts = randn(40, 3, seed=4)
    pts = pts / pts.norm(dim=-1, keepdim=True)
    kern = SquaredExponential(2.0, 1.0, **LOG)
    start = fit_hyperparameters(pts, pts, kernel=kern, config=FitConfig(max_iterations=0))
    assert start.iterations == 0 and not start.converged
    torch.testing.assert_close(start.length_scale, torch.tensor(2.0, dtype=torch.float64))
    res = fit_hyperparameters(pts, pts, kernel=kern, config=FitConfig(max_iterations=400))
    assert objective(res, pts, 3) > objective(start, pts, 3)
    assert torch.isfinite(res.normal_noise).all()
    # the loss settled: the tolerance stopped it before the cap, and the last steps are calm
    assert res.converged and res.iterations < 400
    h = res.history
    assert abs(h[-1] - h[-2]) < 1e-4 * max(abs(h[-1]), 1.0)
    # the initial kernel is copied, never modified
    assert float(kern.length_scale) == pytest.approx(2.0) and not kern.requires_grad


def test_two_scale_fit_learns_every_hyperparameter():
    """Values drawn from a sum of a long and a short SE: the fitter moves all four raw
    parameters, puts most of the variance back on the long scale, and ties the slope to the
    kernel's slope length (the prior's mean gradient norm)."""
    x = torch.rand(100, 2, generator=torch.Generator().manual_seed(6), dtype=torch.float64) * 3
    long = SquaredExponential(1.0, 1.0)(x, x)
    short = SquaredExponential(0.15, 0.1)(x, x)
    K = long + short + 1e-4 * torch.eye(100, dtype=x.dtype)
    z = torch.randn(100, generator=torch.Generator().manual_seed(7), dtype=x.dtype)
    y = 1.0 + torch.linalg.cholesky(K) @ z
    kern = TwoScaleSquaredExponential(0.5, 0.5, short_ratio=0.5, short_weight=0.5, **LOG)
    res = fit_hyperparameters(x, values=y, kernel=kern, config=FitConfig(max_iterations=100))
    fitted = res.kernel
    assert res.history[-1] < res.history[0]
    for name in ("length_scale", "variance", "short_ratio", "short_weight"):
        assert not torch.equal(getattr(fitted, name), getattr(kern, name)), name
    # the truth: l = 1, rho = 0.15, w = 0.1 / 1.1
    assert 0.6 < float(fitted.length_scale) < 1.6
    assert 0.05 < float(fitted.short_ratio) < 0.35
    assert float(fitted.short_weight) < 0.3
    gvar = fitted.prior_grad_variance(x)
    torch.testing.assert_close(res.normal_scale, mean_slope(2) * gvar.sqrt())
    # the returned posterior is the GP with the fitted kernel
    ref = GPIS(TwoScaleSquaredExponential(**fitted.hyper_state())).condition(
        x, values=y, point_noise=res.point_noise
    )
    xq = randn(5, 2, seed=8).abs()
    torch.testing.assert_close(res.posterior.mean(xq), ref.mean(xq))


def test_iteration_cap_reports_not_converged():
    pts = randn(20, 2, seed=5)
    res = fit_hyperparameters(pts, config=FitConfig(max_iterations=3))
    assert res.iterations == 3 and not res.converged


def test_smooth_bound_keeps_a_gradient():
    """The interval is smooth: from just inside the upper bound the fit can come back."""
    x = torch.rand(60, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 3
    y = sample_prior(x, 0.3, 1.0, 1e-4, seed=2)
    kern = SquaredExponential(
        4.95,
        1.0,
        length_scale_constraint=Interval(0.05, 5.0, log=True),
        **{"variance_constraint": Positive(log=True)},
    )
    res = fit_hyperparameters(x, values=y, kernel=kern, config=FitConfig(max_iterations=30))
    # a clamp at the bound would leave l at 5 (zero gradient); the smooth interval moves it
    assert float(res.length_scale) < 4.5
    assert all(b < a for a, b in zip(res.history, res.history[1:], strict=False))


def test_fit_bad_arguments():
    x = randn(5, 2)
    with pytest.raises(InputDataError, match="length_scale"):
        fit_hyperparameters(x, kernel=SquaredExponential(length_scale=-1.0))
    with pytest.raises(InputDataError, match="point_std"):
        fit_hyperparameters(x, point_std=-1.0)
    with pytest.raises(ValueError, match="max_iterations"):
        fit_hyperparameters(x, config=FitConfig(max_iterations=-1))
    with pytest.raises(TypeError, match="kernel"):
        fit_hyperparameters(x, kernel="rbf")


def test_loo_objective_recovers_length_scale_and_raises_its_own_objective():
    """Fitting the leave-one-out density instead finds the same length scales (prior draws)."""
    x = torch.rand(2, 120, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 3
    ls_true = torch.tensor([0.3, 0.8], dtype=torch.float64)
    y = torch.stack([sample_prior(x[i], float(ls_true[i]), 1.0, 1e-4, seed=i) for i in range(2)])
    c0 = mean_slope(2) * math.sqrt(0.5) / 0.5
    kw = {"values": y, "kernel": SquaredExponential(0.5, 0.5, **LOG), "point_std": 0.1 / c0}
    start = fit_hyperparameters(x, config=FitConfig(max_iterations=0), **kw)
    res = fit_hyperparameters(x, config=FitConfig(max_iterations=80, objective="loo"), **kw)
    torch.testing.assert_close(res.length_scale, ls_true, rtol=0.25, atol=0)
    assert res.history[-1] == pytest.approx(-float(res.posterior.loo_log_predictive().sum()), 1e-3)
    assert float(res.posterior.loo_log_predictive().sum()) > float(
        start.posterior.loo_log_predictive().sum()
    )
    with pytest.raises(InputDataError, match="objective"):
        FitConfig(objective="cv")
