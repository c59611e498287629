import pytest
import torch
from torch.func import grad, hessian, jacfwd, vmap

from tests.helpers import TOL, randn
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.gp.constraints import Interval
from torch_gpis.gp.kernels import (
    Matern52,
    SquaredExponential,
    TwoScaleMatern52,
    TwoScaleSquaredExponential,
)

KERNELS = (
    lambda: SquaredExponential(length_scale=0.7, variance=1.3),
    lambda: Matern52(length_scale=0.9, variance=0.8),
    lambda: TwoScaleSquaredExponential(0.9, 1.1, short_ratio=0.35, short_weight=0.4),
    lambda: TwoScaleMatern52(0.9, 1.1, short_ratio=0.35, short_weight=0.4),
)


def pairwise(fn, x1, x2):
    """Apply a per-pair function over all (m, n) pairs: (M, d), (N, d) -> (M, N, ...)."""
    return vmap(lambda a: vmap(lambda b: fn(a, b))(x2))(x1)


def scalar(kernel):
    return lambda a, b: kernel(a[None], b[None])[0, 0]


@pytest.mark.parametrize("make", KERNELS)
@pytest.mark.parametrize("d", [1, 2, 3])
def test_blocks_match_autograd(make, d):
    kernel = make()
    x1, x2 = randn(5, d, seed=1), randn(4, d, seed=2)
    k = scalar(kernel)
    tol = TOL[torch.float64]
    torch.testing.assert_close(kernel(x1, x2), pairwise(k, x1, x2), **tol)
    torch.testing.assert_close(
        kernel.value_grad(x1, x2), pairwise(lambda a, b: grad(k, 1)(a, b), x1, x2), **tol
    )
    torch.testing.assert_close(
        kernel.grad_value(x1, x2), pairwise(lambda a, b: grad(k, 0)(a, b), x1, x2), **tol
    )
    gg = pairwise(lambda a, b: jacfwd(grad(k, 0), 1)(a, b), x1, x2)
    torch.testing.assert_close(kernel.grad_grad(x1, x2), gg, **tol)
    hv = pairwise(lambda a, b: hessian(k, 0)(a, b), x1, x2)
    torch.testing.assert_close(kernel.hess_value(x1, x2), hv, **tol)
    hg = pairwise(lambda a, b: jacfwd(hessian(k, 0), 1)(a, b), x1, x2)
    torch.testing.assert_close(kernel.hess_grad(x1, x2), hg, **tol)


@pytest.mark.parametrize("make", KERNELS)
def test_prior_variances_at_zero_distance(make):
    kernel = make()
    x = randn(1, 3, seed=3)
    k = scalar(kernel)
    torch.testing.assert_close(kernel.prior_variance(x), kernel(x, x)[0, 0])
    gg = jacfwd(grad(k, 0), 1)(x[0], x[0] + 1e-9)
    torch.testing.assert_close(
        kernel.prior_grad_variance(x) * torch.eye(3, dtype=x.dtype), gg, atol=1e-6, rtol=1e-6
    )


@pytest.mark.parametrize("make", KERNELS)
def test_cov_block_layout(make):
    """cov() = [[K, value_grad], [grad_value, grad_grad]] with gradients point-major."""
    kernel = make()
    d = 3
    xa, xb, xc = randn(4, d, seed=4), randn(3, d, seed=5), randn(2, d, seed=6)
    full = kernel.cov(xa, xb, xc, xc)
    M, Ng, N = 4, 3, 2
    assert full.shape == (M + Ng * d, N + N * d)
    torch.testing.assert_close(full[:M, :N], kernel(xa, xc))
    torch.testing.assert_close(full[:M, N:], kernel.value_grad(xa, xc).reshape(M, N * d))
    gv = kernel.grad_value(xb, xc).permute(0, 2, 1).reshape(Ng * d, N)
    torch.testing.assert_close(full[M:, :N], gv)
    gg = kernel.grad_grad(xb, xc).permute(0, 2, 1, 3).reshape(Ng * d, N * d)
    torch.testing.assert_close(full[M:, N:], gg)
    # symmetric when both sides are the same set
    sym = kernel.cov(xa, xa, xa, xa)
    torch.testing.assert_close(sym, sym.mT)
    assert torch.linalg.eigvalsh(sym).min() > -1e-10


@pytest.mark.parametrize("make", KERNELS)
@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("which", ["both", "values", "grads"])
def test_mean_terms_equal_dense_contraction(make, d, which):
    kernel = make()
    xq, x = randn(6, d, seed=7), randn(5, d, seed=8)
    av = randn(5, seed=10) if which != "grads" else None
    ag = randn(5, d, seed=11) if which != "values" else None
    f, g, h = kernel.mean_terms(xq, x, av, ag, 2)
    w = torch.cat([t.flatten() for t in (av, ag) if t is not None])
    xv, xg = (x if av is not None else None), (x if ag is not None else None)

    def mean_fn(z):
        return kernel.cov(z[None], None, xv, xg)[0] @ w

    torch.testing.assert_close(f, vmap(mean_fn)(xq), **TOL[torch.float64])
    torch.testing.assert_close(g, vmap(grad(mean_fn))(xq), **TOL[torch.float64])
    torch.testing.assert_close(h, vmap(hessian(mean_fn))(xq), **TOL[torch.float64])


@pytest.mark.parametrize("make", KERNELS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("which", ["both", "values", "grads"])
def test_mean_terms_expanded_orders_equal_direct_differences(make, dtype, which):
    """Orders 0/1 (expanded sums as matmuls) match the direct-difference order-2 path.

    Far from the origin (offset 50 length scales) and with queries on the sites, where the
    expansion ``|q|^2 + |x|^2 - 2 q.x`` would cancel badly without its centring.
    """
    kernel = make()
    kernel.length_scale = torch.tensor([0.7, 1.3], dtype=dtype).reshape(2, 1)
    x = (randn(2, 3, 7, 3, seed=40) + 50.0).to(dtype)
    xq = torch.cat([x[..., :2, :], (randn(2, 3, 9, 3, seed=41) + 50.0).to(dtype)], -2)
    av = randn(2, 3, 7, seed=42).to(dtype) if which != "grads" else None
    ag = randn(2, 3, 7, 3, seed=43).to(dtype) if which != "values" else None
    f2, g2, _ = kernel.mean_terms(xq, x, av, ag, 2, direct=True)
    (f0,) = kernel.mean_terms(xq, x, av, ag, 0)
    f1, g1 = kernel.mean_terms(xq, x, av, ag, 1)
    tol = TOL[dtype]
    torch.testing.assert_close(f0, f2, **tol)
    torch.testing.assert_close(f1, f2, **tol)
    torch.testing.assert_close(g1, g2, **tol)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("which", ["both", "values", "grads"])
def test_mean_terms_expanded_hessian_equals_direct_differences(d, dtype, which):
    """Order 2 of the squared exponential (expanded, matmuls only) matches the direct path.

    Batched length scales, sites 50 length scales off the origin, queries on the sites and
    near them. float64 agrees to ~1e-10 relative to each output's size; float32 to the
    package's float32 tolerance.
    """
    kernel = SquaredExponential(variance=1.3)
    kernel.length_scale = torch.tensor([0.7, 1.3], dtype=dtype).reshape(2, 1)
    x = (randn(2, 3, 7, d, seed=50) + 50.0).to(dtype)
    near = x[..., 2:5, :] + 0.01 * randn(2, 3, 3, d, seed=51).to(dtype)
    xq = torch.cat([x, near, (randn(2, 3, 6, d, seed=52) + 50.0).to(dtype)], -2)
    av = randn(2, 3, 7, seed=53).to(dtype) if which != "grads" else None
    ag = randn(2, 3, 7, d, seed=54).to(dtype) if which != "values" else None
    got = kernel.mean_terms(xq, x, av, ag, 2)
    ref = kernel.mean_terms(xq, x, av, ag, 2, direct=True)
    for out, want in zip(got, ref, strict=True):
        assert out.shape == want.shape and out.dtype == dtype
        if dtype == torch.float64:
            scale = float(want.abs().max())
            torch.testing.assert_close(out, want, rtol=1e-10, atol=1e-10 * scale)
        else:
            torch.testing.assert_close(out, want, **TOL[dtype])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize(
    ("two_scale", "short_part"),
    [(TwoScaleSquaredExponential, SquaredExponential), (TwoScaleMatern52, Matern52)],
)
def test_two_scale_is_the_sum_of_its_parts(dtype, two_scale, short_part):
    """Values, derivative blocks and the order-2 mean terms of a two-scale kernel equal those
    of its long squared exponential and its short part added, with batched hyperparameters."""
    ls = torch.tensor([0.6, 1.4], dtype=dtype)
    rho = torch.tensor([0.3, 0.5], dtype=dtype)
    w = torch.tensor([0.2, 0.7], dtype=dtype)
    kernel = two_scale(ls, 1.3, short_ratio=rho, short_weight=w)
    long = SquaredExponential(ls, 1.3 * (1 - w))
    short = short_part(ls * rho, 1.3 * w)
    assert kernel.batch_shape == (2,)
    x1 = (randn(2, 5, 3, seed=60) + 20.0).to(dtype)
    x2 = (randn(2, 4, 3, seed=61) + 20.0).to(dtype)
    tol = TOL[dtype]
    for block in ("forward", "grad_grad", "hess_grad"):
        got = getattr(kernel, block)(x1, x2)
        want = getattr(long, block)(x1, x2) + getattr(short, block)(x1, x2)
        torch.testing.assert_close(got, want, **tol)
    av, ag = randn(2, 4, seed=62).to(dtype), randn(2, 4, 3, seed=63).to(dtype)
    xq = torch.cat([x2[:, :2], x1], -2)
    got = kernel.mean_terms(xq, x2, av, ag, 2)
    direct = kernel.mean_terms(xq, x2, av, ag, 2, direct=True)
    parts = [
        a + b
        for a, b in zip(
            long.mean_terms(xq, x2, av, ag, 2), short.mean_terms(xq, x2, av, ag, 2), strict=True
        )
    ]
    for g, d_, p in zip(got, direct, parts, strict=True):
        torch.testing.assert_close(g, p, **tol)
        torch.testing.assert_close(g, d_, **tol)
    # the slope length: gradient variance s2 / l_g^2
    gvar = kernel.prior_grad_variance(x1)
    torch.testing.assert_close(gvar, 1.3 / kernel.slope_length().square(), **tol)
    torch.testing.assert_close(
        gvar, long.prior_grad_variance(x1) + short.prior_grad_variance(x1), **tol
    )


def test_two_scale_bad_hyperparameters():
    with pytest.raises(InputDataError, match="short_ratio"):
        TwoScaleSquaredExponential(short_ratio=1.5)
    with pytest.raises(InputDataError, match="short_weight"):
        TwoScaleSquaredExponential(short_weight=0.0)
    # the short Matérn keeps at least 1 % of the variance unless told otherwise
    TwoScaleSquaredExponential(short_weight=0.005)
    with pytest.raises(InputDataError, match="short_weight"):
        TwoScaleMatern52(short_weight=0.005)
    TwoScaleMatern52(short_weight=0.005, short_weight_constraint=Interval(0.001, 0.999))


def test_matern_hessian_keeps_direct_path():
    """Matérn's psi_3 diverges at r = 0: its order 2 is the direct path, bit for bit."""
    kernel = Matern52(0.9, 0.8)
    x = randn(7, 3, seed=55)
    xq = torch.cat([x[:3], randn(4, 3, seed=56)])
    av, ag = randn(7, seed=57), randn(7, 3, seed=58)
    got = kernel.mean_terms(xq, x, av, ag, 2)
    ref = kernel.mean_terms(xq, x, av, ag, 2, direct=True)
    for out, want in zip(got, ref, strict=True):
        torch.testing.assert_close(out, want, rtol=0, atol=0)


def test_cov_fast_path_equals_autograd_path():
    """The in-place path (no autograd) and the concatenating path give the same matrix."""
    x1 = randn(2, 4, 3, seed=30)
    x2 = randn(2, 5, 3, seed=31)
    kernel = SquaredExponential(0.8, 1.1)
    fast = kernel.cov(x1, x1, x2, x2)
    slow = kernel.cov(x1.clone().requires_grad_(True), x1, x2, x2)
    torch.testing.assert_close(fast, slow.detach(), rtol=0, atol=0)


def test_batched_hyperparameters_broadcast():
    ls = torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64)
    kernel = SquaredExponential(length_scale=ls, variance=2.0)
    x1, x2 = randn(3, 4, 2, seed=12), randn(3, 5, 2, seed=13)
    out = kernel(x1, x2)
    for b in range(3):
        single = SquaredExponential(length_scale=float(ls[b]), variance=2.0)
        torch.testing.assert_close(out[b], single(x1[b], x2[b]))
    assert kernel.batch_shape == (3,)


def test_float32_matches_float64():
    kernel = SquaredExponential(0.8, 1.1)
    x1, x2 = randn(7, 3, seed=14), randn(6, 3, seed=15)
    ref = kernel.cov(x1, x1, x2, x2)
    out = kernel.cov(x1.float(), x1.float(), x2.float(), x2.float())
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.double(), ref, **TOL[torch.float32])


def test_matern_finite_at_zero_distance():
    kernel = Matern52(0.5, 1.0)
    x = randn(3, 3, seed=16)
    for block in (kernel.grad_grad(x, x), kernel.hess_grad(x, x)):
        assert torch.isfinite(block).all()


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_hyperparameters(bad):
    with pytest.raises(InputDataError, match="length_scale"):
        SquaredExponential(length_scale=bad)
    with pytest.raises(InputDataError, match="variance"):
        Matern52(variance=bad)


def test_mismatched_dimensions():
    with pytest.raises(ShapeError, match="share d"):
        SquaredExponential()(randn(3, 2), randn(3, 3))


def test_two_scale_random_features_refused_clearly():
    """Pathwise samples need a known spectral density: the two-scale kernel gets a clear error."""
    from torch_gpis import GPIS
    from torch_gpis.errors import ArgumentTypeError

    post = GPIS(TwoScaleSquaredExponential(0.5, 1.0)).condition(randn(4, 3, seed=70))
    with pytest.raises(ArgumentTypeError, match="TwoScaleSquaredExponential"):
        post.sample_paths(2)
