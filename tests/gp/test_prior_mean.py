"""The unit-slope ellipsoid prior mean: derivatives, slope on the surface, state round trip."""

import pytest
import torch

from tests.helpers import TOL, autograd_grad_hess, gen
from torch_gpis import GPIS, SquaredExponential
from torch_gpis.gp.gpis import Posterior
from torch_gpis.gp.prior_mean import EllipsoidMean, fit_ellipsoid

AXES = (0.08, 0.07, 0.02)  # a plate: the radial distance's slope is 2.5x too steep across it


def _plate(dtype=torch.float64, n=2000):
    u = torch.randn(n, 3, generator=gen(5), dtype=dtype)
    u = u / u.norm(dim=-1, keepdim=True)
    axes = torch.tensor(AXES, dtype=dtype)
    return u * axes, axes


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_unit_slope_derivatives_match_autograd(dtype):
    pts, _ = _plate(dtype, 60)
    pts = torch.stack([pts, 0.5 * pts + 0.1])
    prior = fit_ellipsoid(pts, torch.ones(2, 60, dtype=torch.bool),
                          torch.tensor([0.05, 0.02], dtype=dtype), unit_slope=True)  # fmt: skip
    x = 0.1 * torch.randn(2, 9, 3, generator=gen(3), dtype=dtype)
    f, g, h = prior.mean_grad_hess(x)
    f_ref, g_ref, h_ref = autograd_grad_hess(prior.mean, x)
    tol = TOL[dtype] if dtype == torch.float64 else {"atol": 1e-3, "rtol": 1e-3}
    torch.testing.assert_close(f, f_ref, **tol)
    torch.testing.assert_close(g, g_ref, **tol)
    torch.testing.assert_close(h, h_ref, **tol)
    assert bool((prior.mean(prior.center.unsqueeze(-2)) < -0.5).all())  # inside
    assert bool((prior.mean(prior.center.unsqueeze(-2) + 5.0) > 0.99).all())


def test_unit_slope_is_one_over_tau_across_every_axis():
    pts, axes = _plate()
    tau = torch.tensor(0.05, dtype=torch.float64)
    mask = torch.ones(pts.shape[0], dtype=torch.bool)
    unit = fit_ellipsoid(pts, mask, tau, unit_slope=True)
    radial = fit_ellipsoid(pts, mask, tau)
    # the fitted ellipsoid's own surface points along its principal axes
    evals, evecs = torch.linalg.eigh(unit.shape)
    tips = unit.center + (evecs / evals.sqrt()).mT  # (3, 3): one point per axis
    slope_unit = unit.mean_and_grad(tips)[1].norm(dim=-1) * tau
    slope_radial = radial.mean_and_grad(tips)[1].norm(dim=-1) * tau
    torch.testing.assert_close(slope_unit, torch.ones(3, dtype=torch.float64), atol=0.01, rtol=0)
    # the radial distance is R / a too steep across the short axis (the plate's thickness)
    assert float(slope_radial.max()) > 2.0
    # both are zero on the ellipsoid
    assert float(unit.mean(tips).abs().max()) < 1e-6


def test_unit_slope_survives_state_dict_and_to():
    pts, _ = _plate(n=30)
    prior = fit_ellipsoid(pts, torch.ones(30, dtype=torch.bool), torch.tensor(0.05).double(),
                          unit_slope=True)  # fmt: skip
    post = GPIS(SquaredExponential(0.05, 1.0), prior_mean=prior).condition(pts[:10], None)
    again = Posterior.from_state_dict(post.state_dict())
    x = 0.1 * torch.randn(7, 3, generator=gen(2), dtype=torch.float64)
    torch.testing.assert_close(again.mean(x), post.mean(x))
    assert isinstance(again.prior_mean, EllipsoidMean) and again.prior_mean.unit_slope
    assert prior.to(dtype=torch.float32).unit_slope
