"""Tests of torch_gpis.gp.pathwise: posterior function samples by Matheron's rule.

The sample mean and covariance of the pathwise samples equal the posterior's exactly in
expectation (each sample has its own features, whose covariance is the kernel's), so the Monte
Carlo checks below compare within a few standard errors.
"""

import pytest
import torch

from tests.helpers import TOL, autograd_grad_hess, gen, randn, unit
from torch_gpis import GPIS, Matern52, SquaredExponential
from torch_gpis.errors import (
    ArgumentTypeError,
    DeviceDtypeError,
    GPISError,
    InputDataError,
    ShapeError,
)
from torch_gpis.gp.kernels import StationaryKernel
from torch_gpis.gp.pathwise import PathwiseSample
from torch_gpis.gp.prior_mean import EllipsoidMean

F64 = torch.float64
S = 4000  # Monte Carlo samples
Z_MAX = 4.5  # standard errors allowed (fixed seeds: the test is deterministic)


def padded_posterior(kernel, full_noise: bool, garbage: float = float("nan")):
    """A batch of 2 objects in 2-D: values + gradients with a padded second member, then an
    update with value observations only (a second factor block without gradients)."""
    x = randn(2, 5, 2, seed=1)
    n = unit(randn(2, 5, 2, seed=2))
    mask = torch.ones(2, 5, dtype=torch.bool)
    mask[1, 3:] = False
    x[1, 3:] = garbage
    n[1, 3:] = garbage
    if full_noise:  # non-diagonal normal noise: the eigh square root
        normal_noise = torch.tensor([[0.10, 0.04], [0.04, 0.06]], dtype=F64).expand(2, 5, 2, 2)
    else:
        normal_noise = 0.08
    post = GPIS(kernel, prior_mean=1.0).condition(
        x, n, point_noise=0.05, normal_noise=normal_noise, mask=mask, normal_scale=1.3
    )
    return post.update(randn(2, 2, 2, seed=3), point_noise=0.02)


def queries(post):
    """Two queries at observation sites (where the noise matters) and two elsewhere."""
    xq = torch.cat([post.blocks[0].points[:, :1], post.blocks[1].points[:, :1]], -2)
    return torch.cat([xq, randn(2, 2, 2, seed=4)], -2)  # (2, 4, 2)


def _z_cov(sample_cov, cov):
    """Standard errors of a sample covariance (Gaussian fourth moments)."""
    var = cov.diagonal(dim1=-2, dim2=-1)
    se = ((var.unsqueeze(-1) * var.unsqueeze(-2) + cov.square()) / S).sqrt()
    return (sample_cov - cov) / se


@pytest.mark.parametrize(
    "kernel, full_noise", [(SquaredExponential(0.9, 0.7), False), (Matern52(1.1, 0.6), True)]
)
def test_sample_moments_match_posterior(kernel, full_noise):
    post = padded_posterior(kernel, full_noise)
    xq = queries(post)
    paths = post.sample_paths(S, generator=gen(10), num_features=1024)
    assert paths.batch_shape == torch.Size((S, 2))
    f, g = paths.mean_and_grad(xq)  # (S, 2, 4), (S, 2, 4, 2)

    mean, grad = post.mean_and_grad(xq)
    cov = post.covariance(xq)
    fm = f.mean(0)
    fc = torch.einsum("sbi,sbj->bij", f - fm, f - fm) / (S - 1)
    z_mean = (fm - mean) / (cov.diagonal(dim1=-2, dim2=-1) / S).sqrt()
    assert float(z_mean.abs().max()) < Z_MAX
    assert float(_z_cov(fc, cov).abs().max()) < Z_MAX

    gcov = post.grad_covariance(xq)  # (2, 4, 2, 2)
    gm = g.mean(0)
    gc = torch.einsum("sbmi,sbmj->bmij", g - gm, g - gm) / (S - 1)
    z_gmean = (gm - grad) / (gcov.diagonal(dim1=-2, dim2=-1) / S).sqrt()
    assert float(z_gmean.abs().max()) < Z_MAX
    assert float(_z_cov(gc, gcov).abs().max()) < Z_MAX


def test_masked_observations_do_not_affect_samples():
    kernel = SquaredExponential(0.9, 0.7)
    xq = randn(2, 6, 2, seed=5)
    a = padded_posterior(kernel, True, garbage=float("nan")).sample_paths(7, generator=gen(3))
    b = padded_posterior(kernel, True, garbage=3.0).sample_paths(7, generator=gen(3))
    for u, v in zip(a.mean_grad_hess(xq), b.mean_grad_hess(xq), strict=True):
        assert bool(torch.isfinite(u).all())
        torch.testing.assert_close(u, v, **TOL[F64])


@pytest.mark.parametrize("kernel", [SquaredExponential(0.7, 1.1), Matern52(0.9, 0.8)])
def test_sample_derivatives_match_autograd(kernel):
    post = padded_posterior(kernel, False)
    paths = post.sample_paths(3, generator=gen(6), num_features=256)
    xq = randn(3, 2, 5, 2, seed=7)
    f, g, h = paths.mean_grad_hess(xq)
    assert f.shape == (3, 2, 5) and g.shape == (3, 2, 5, 2) and h.shape == (3, 2, 5, 2, 2)
    fa, ga, ha = autograd_grad_hess(paths.mean, xq)
    torch.testing.assert_close(f, fa, **TOL[F64])
    torch.testing.assert_close(g, ga, **TOL[F64])
    torch.testing.assert_close(h, ha, **TOL[F64])
    f1, g1 = paths.mean_and_grad(xq)
    torch.testing.assert_close(f1, f, **TOL[F64])
    torch.testing.assert_close(g1, g, **TOL[F64])
    # shared queries (M, d) broadcast against the whole (n, B) batch
    torch.testing.assert_close(paths.mean(xq[0, 0]), paths.mean(xq[0, 0].expand(3, 2, 5, 2)))


def test_samples_are_differentiable_in_the_observations():
    xq = randn(4, 2, seed=8)
    n = unit(randn(4, 2, seed=9))

    def fn(points):
        post = GPIS(SquaredExponential(0.8, 0.9)).condition(points, n, point_noise=0.01)
        return post.sample_paths(2, generator=gen(12), num_features=32).mean_and_grad(xq)

    points = randn(4, 2, seed=10).requires_grad_(True)
    assert torch.autograd.gradcheck(fn, (points,))


def test_samples_are_differentiable_in_the_length_scale():
    x, n, xq = randn(4, 2, seed=14), unit(randn(4, 2, seed=15)), randn(3, 2, seed=16)

    def fn(log_ls):
        kernel = SquaredExponential(log_ls.exp(), 0.8)
        post = GPIS(kernel).condition(x, n, point_noise=0.01)
        return post.sample_paths(2, generator=gen(17), num_features=32).mean(xq)

    assert torch.autograd.gradcheck(fn, (torch.tensor(-0.2, dtype=F64, requires_grad=True),))


def test_shaped_prior_mean_and_many_sites():
    """A Potential prior mean is added to every sample; many sites are evaluated in chunks."""
    centre = torch.zeros(2, dtype=F64)
    prior = EllipsoidMean(
        centre,
        4.0 * torch.eye(2, dtype=F64),
        torch.tensor(0.5, dtype=F64),
        torch.tensor(0.3, dtype=F64),
    )
    x = 0.5 * unit(randn(150, 2, seed=18))  # on the ellipsoid: the data agree with the prior
    post = GPIS(SquaredExponential(0.4, 0.05), prior_mean=prior).condition(
        x, unit(x), point_noise=1e-3, normal_noise=1e-2, normal_scale=1 / 0.3
    )
    xq = torch.tensor([[0.0, 0.0], [0.9, 0.1], [0.2, -0.6]], dtype=F64)
    n = 1000
    paths = post.sample_paths(n, generator=gen(19), num_features=256)
    f = paths.mean(xq)
    se = (post.variance(xq) / n).sqrt()
    assert float(((f.mean(0) - post.mean(xq)) / se).abs().max()) < Z_MAX


def test_seeded_generator_is_deterministic_and_protocol():
    post = padded_posterior(SquaredExponential(0.9, 0.7), False)
    xq = randn(5, 2, seed=13)
    a = post.sample_paths(4, generator=gen(1)).mean(xq)
    b = post.sample_paths(4, generator=gen(1)).mean(xq)
    c = post.sample_paths(4, generator=gen(2)).mean(xq)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)
    paths = post.sample_paths(4, generator=gen(1))
    assert isinstance(paths, PathwiseSample)
    assert (paths.dim, paths.dtype, paths.device) == (2, F64, post.device)
    assert paths.batch_shape == torch.Size((4,)) + post.batch_shape
    # float32 works (its generator draws other numbers than float64's, so no comparison)
    p32 = post.to(dtype=torch.float32).sample_paths(4, generator=gen(1))
    f32 = p32.mean(xq.float())
    assert p32.dtype == torch.float32 and f32.dtype == torch.float32
    assert bool(torch.isfinite(f32).all())
    # Potential.to moves a sample
    torch.testing.assert_close(
        paths.to(dtype=torch.float32).mean(xq.float()).double(), a, atol=1e-4, rtol=1e-4
    )


class _Cauchy(StationaryKernel):
    def radial(self, s, ls, order):
        out = [1.0 / (1.0 + s / ls.square())]
        for k in range(order):
            out.append(out[-1] * (-(k + 1)) / (ls.square() + s))
        return out


def test_bad_arguments_raise():
    post = padded_posterior(SquaredExponential(0.9, 0.7), False)
    for n in (0, -3, 2.5, True, "4"):
        with pytest.raises(GPISError, match="`n`"):
            post.sample_paths(n)
    with pytest.raises(InputDataError, match="num_features"):
        post.sample_paths(3, num_features=0)
    other = GPIS(_Cauchy(1.0)).condition(randn(3, 2, seed=0))
    with pytest.raises(ArgumentTypeError, match="_Cauchy"):
        other.sample_paths(3)
    paths = post.sample_paths(2, generator=gen(0))
    with pytest.raises(ShapeError, match="`x`"):
        paths.mean(randn(4, 3, seed=0))
    with pytest.raises(DeviceDtypeError, match="`x`"):
        paths.mean(randn(4, 2, seed=0).float())
