import math
import warnings

import pytest
import torch

import torch_gpis
from tests.helpers import (
    BATCH_SHAPES,
    TOL,
    autograd_grad_hess,
    dense_posterior,
    fibonacci_sphere,
    randn,
    unit,
)
from torch_gpis import GPIS, Matern52, NumericalWarning, SquaredExponential
from torch_gpis.errors import DeviceDtypeError, InputDataError, ShapeError

F64 = TOL[torch.float64]


def problem(d, N=6, seed=0, batch=()):
    x = randn(*batch, N, d, seed=seed)
    n = unit(randn(*batch, N, d, seed=seed + 1))
    return x, n


@pytest.mark.parametrize("kernel", [SquaredExponential(0.9, 1.2), Matern52(1.1, 0.7)])
@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("with_normals", [True, False])
def test_posterior_matches_dense_reference(kernel, d, with_normals):
    x, n = problem(d, N=5, seed=d)
    n = n if with_normals else None
    sv2 = torch.linspace(1e-3, 5e-3, 5, dtype=torch.float64)
    Sg = torch.eye(d, dtype=torch.float64) * 1e-2 + 0.003 * torch.ones(d, d, dtype=torch.float64)
    Sg = Sg.expand(5, d, d)
    xq = randn(7, d, seed=99)
    post = GPIS(kernel, prior_mean=1.0).condition(
        x, n, point_noise=sv2, normal_noise=Sg if with_normals else 1e-3, normal_scale=1.7
    )
    m, g, v, lml = dense_posterior(kernel, 1.0, x, n, sv2, Sg, xq, normal_scale=1.7)
    f, gr = post.mean_and_grad(xq)
    # autograd of the Matern profile at r = 0 cancels catastrophically ((1 + 2 rho/3) - (1 + rho)
    # at rho ~ 1e-9), so the *reference* Gram matrix is only good to ~1e-7 there (amplified by the
    # solve); the Matern blocks themselves are checked at r != 0 in test_kernels. SE is exact.
    tol = F64 if isinstance(kernel, SquaredExponential) else {"atol": 1e-4, "rtol": 1e-4}
    torch.testing.assert_close(f, m, **tol)
    torch.testing.assert_close(gr, g, **tol)
    torch.testing.assert_close(post.variance(xq), v, **tol)
    torch.testing.assert_close(post.log_marginal_likelihood(), lml, **tol)


@pytest.mark.parametrize("kernel", [SquaredExponential(0.9, 1.2), Matern52(1.1, 0.7)])
@pytest.mark.parametrize("d", [1, 2, 3])
def test_mean_grad_hess_match_autograd(kernel, d):
    x, n = problem(d, N=8, seed=10 + d)
    post = GPIS(kernel).condition(x, n)
    xq = randn(6, d, seed=20)
    f, g, h = post.mean_grad_hess(xq)
    fa, ga, ha = autograd_grad_hess(post.mean, xq)
    torch.testing.assert_close(f, fa, **F64)
    torch.testing.assert_close(g, ga, **F64)
    torch.testing.assert_close(h, ha, atol=1e-8, rtol=1e-7)
    torch.testing.assert_close(post.mean_and_variance(xq)[0], f, **F64)


def test_gradient_covariance_matches_dense():
    """grad_covariance = cov of the posterior gradient, by conditioning the joint dense Gaussian."""
    kernel = SquaredExponential(0.8, 1.0)
    d = 2
    x, n = problem(d, N=4, seed=3)
    post = GPIS(kernel).condition(x, n, point_noise=1e-3, normal_noise=1e-2)
    xq = randn(3, d, seed=4)
    Kqq = kernel.cov(None, xq, None, xq)
    Kqo = kernel.cov(None, xq, x, x)
    Koo = kernel.cov(x, x, x, x) + torch.diag(
        torch.cat([torch.full((4,), 1e-3), torch.full((8,), 1e-2)]).double()
    )
    C = Kqq - Kqo @ torch.linalg.solve(Koo, Kqo.T)
    blocks = torch.stack([C[i * d : (i + 1) * d, i * d : (i + 1) * d] for i in range(3)])
    torch.testing.assert_close(post.grad_covariance(xq), blocks, **F64)
    torch.testing.assert_close(post.grad_variance(xq), blocks.diagonal(dim1=-2, dim2=-1), **F64)


def test_paper_fig2_one_dimensional_segment():
    """Object [2, 3], bias 1: zero crossings at 2 and 3; variance vanishes there, prior far away."""
    kernel = SquaredExponential(length_scale=1.0, variance=1.0)
    x = torch.tensor([[2.0], [3.0]], dtype=torch.float64)
    n = torch.tensor([[-1.0], [1.0]], dtype=torch.float64)
    post = GPIS(kernel, 1.0).condition(x, n, point_noise=1e-8, normal_noise=1e-8)
    grid = torch.linspace(-2, 7, 9001, dtype=torch.float64)[:, None]
    f = post.mean(grid)
    s = torch.sign(f)
    idx = torch.nonzero(s[1:] != s[:-1]).flatten()
    roots = []
    for i in idx:  # linear interpolation between the grid points bracketing each sign change
        x0, x1, f0, f1 = grid[i, 0], grid[i + 1, 0], f[i], f[i + 1]
        roots.append(float(x0 - f0 * (x1 - x0) / (f1 - f0)))
    assert len(roots) == 2
    assert roots[0] == pytest.approx(2.0, abs=1e-4) and roots[1] == pytest.approx(3.0, abs=1e-4)
    assert bool((post.mean(torch.tensor([[2.5]], dtype=torch.float64)) < 0).all())
    v = post.variance(torch.tensor([[2.0], [3.0], [40.0]], dtype=torch.float64))
    assert float(v[:2].max()) < 1e-6
    assert float(v[2]) == pytest.approx(1.0, abs=1e-12)
    assert float(post.mean(torch.tensor([[40.0]], dtype=torch.float64))) == pytest.approx(1.0)


def ray_root(post, center, direction, hi=3.0):
    """Distance along rays from ``center`` where the posterior mean crosses zero (bisection)."""
    lo = torch.zeros(direction.shape[0], dtype=direction.dtype)
    hi = torch.full_like(lo, hi)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        f = post.mean(center + mid[:, None] * direction)
        inside = f < 0
        lo = torch.where(inside, mid, lo)
        hi = torch.where(inside, hi, mid)
    return 0.5 * (lo + hi)


def test_sphere_zero_level_set():
    pts = fibonacci_sphere(80)
    post = GPIS(SquaredExponential(length_scale=0.6, variance=1.0)).condition(
        pts, pts, point_noise=1e-6, normal_noise=1e-4
    )
    dirs = unit(randn(200, 3, seed=5))
    r = ray_root(post, torch.zeros(3, dtype=torch.float64), dirs)
    assert float((r - 1.0).abs().max()) < 0.02
    assert float(post.mean(torch.zeros(1, 3, dtype=torch.float64))) < 0


def test_ellipsoid_zero_level_set():
    axes = torch.tensor([1.0, 0.7, 0.5], dtype=torch.float64)
    u = fibonacci_sphere(150)
    pts = u * axes
    normals = unit(pts / axes.square())
    post = GPIS(SquaredExponential(length_scale=0.5, variance=1.0)).condition(
        pts, normals, point_noise=1e-6, normal_noise=1e-4
    )
    dirs = unit(randn(200, 3, seed=6))
    r = ray_root(post, torch.zeros(3, dtype=torch.float64), dirs)
    true = 1.0 / (dirs / axes).norm(dim=-1)
    assert float((r - true).abs().max()) < 0.02


@pytest.mark.parametrize("batch", BATCH_SHAPES[1:])
def test_batched_with_masks_equals_loop(batch):
    d, N = 3, 9
    x, n = problem(d, N=N, seed=7, batch=batch)
    counts = torch.randint(3, N + 1, batch, generator=torch.Generator().manual_seed(1))
    mask = torch.arange(N) < counts[..., None]
    normal_mask = mask & (torch.rand(mask.shape, generator=torch.Generator().manual_seed(2)) < 0.7)
    x = torch.where(mask[..., None], x, torch.nan)  # padding may hold anything
    kernel = SquaredExponential(0.8, 1.0)
    post = GPIS(kernel).condition(x, n, mask=mask, normal_mask=normal_mask, point_noise=1e-3)
    xq = randn(*batch, 5, d, seed=8)
    f, g, h = post.mean_grad_hess(xq)
    v = post.variance(xq)
    lml = post.log_marginal_likelihood()
    for idx in torch.cartesian_prod(*[torch.arange(s) for s in batch]).reshape(-1, len(batch)):
        i = tuple(idx.tolist())
        c = int(counts[i])
        single = GPIS(kernel).condition(
            x[i][:c], n[i][:c], normal_mask=normal_mask[i][:c], point_noise=1e-3
        )
        fs, gs, hs = single.mean_grad_hess(xq[i])
        torch.testing.assert_close(f[i], fs, **F64)
        torch.testing.assert_close(g[i], gs, **F64)
        torch.testing.assert_close(h[i], hs, **F64)
        torch.testing.assert_close(v[i], single.variance(xq[i]), **F64)
        torch.testing.assert_close(lml[i], single.log_marginal_likelihood(), **F64)


def test_normal_mask_equals_dense_without_those_normals():
    d = 2
    x, n = problem(d, N=5, seed=9)
    nm = torch.tensor([True, False, True, False, True])
    post = GPIS(SquaredExponential(0.9, 1.0)).condition(
        x, n, normal_mask=nm, point_noise=1e-3, normal_noise=1e-2
    )
    # reference: values at all five points, gradients at three of them, by an explicit joint
    kernel = post.kernel
    K = kernel.cov(x, x[nm], x, x[nm])
    K = K + torch.diag(torch.cat([torch.full((5,), 1e-3), torch.full((6,), 1e-2)]).double())
    y = torch.cat([-torch.ones(5, dtype=torch.float64), n[nm].flatten()])
    xq = randn(4, d, seed=10)
    ref = 1.0 + kernel.cov(xq, None, x, x[nm]) @ torch.linalg.solve(K, y)
    torch.testing.assert_close(post.mean(xq), ref, **F64)


@pytest.mark.parametrize("batch", [(), (3,)])
def test_update_equals_condition(batch):
    d = 3
    x, n = problem(d, N=12, seed=11, batch=batch)
    noise = (
        torch.rand(*batch, 12, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
        * 1e-3
    )
    gp = GPIS(SquaredExponential(0.7, 1.3))
    full = gp.condition(x, n, point_noise=noise)
    part = gp.condition(x[..., :5, :], n[..., :5, :], point_noise=noise[..., :5])
    part = part.update(x[..., 5:9, :], n[..., 5:9, :], point_noise=noise[..., 5:9])
    part = part.update(x[..., 9:, :], None, point_noise=noise[..., 9:])  # points only
    ref = gp.condition(x[..., :9, :], n[..., :9, :], point_noise=noise[..., :9]).update(
        x[..., 9:, :], point_noise=noise[..., 9:]
    )
    xq = randn(*batch, 6, d, seed=12)
    for fa, fb in zip(part.mean_grad_hess(xq), ref.mean_grad_hess(xq), strict=True):
        torch.testing.assert_close(fa, fb, atol=1e-8, rtol=0)
    torch.testing.assert_close(part.variance(xq), ref.variance(xq), atol=1e-8, rtol=0)
    lml_a, lml_b = part.log_marginal_likelihood(), ref.log_marginal_likelihood()
    torch.testing.assert_close(lml_a, lml_b, atol=1e-8, rtol=0)
    # with all normals: the update must agree with one condition on everything to 1e-8
    p2 = gp.condition(x[..., :7, :], n[..., :7, :], point_noise=noise[..., :7]).update(
        x[..., 7:, :], n[..., 7:, :], point_noise=noise[..., 7:]
    )
    for fa, fb in zip(p2.mean_grad_hess(xq), full.mean_grad_hess(xq), strict=True):
        torch.testing.assert_close(fa, fb, atol=1e-8, rtol=0)
    torch.testing.assert_close(p2.variance(xq), full.variance(xq), atol=1e-8, rtol=0)
    torch.testing.assert_close(p2.grad_variance(xq), full.grad_variance(xq), atol=1e-8, rtol=0)
    torch.testing.assert_close(
        p2.log_marginal_likelihood(), full.log_marginal_likelihood(), atol=1e-8, rtol=0
    )


def test_update_with_mask():
    d = 2
    x, n = problem(d, N=8, seed=13)
    gp = GPIS(SquaredExponential(0.9, 1.0))
    mask = torch.tensor([True, True, False, True])
    post = gp.condition(x[:4], n[:4]).update(x[4:], n[4:], mask=mask)
    keep = torch.tensor([True] * 4 + mask.tolist())
    ref = gp.condition(x[keep], n[keep])
    xq = randn(5, d, seed=14)
    torch.testing.assert_close(post.mean(xq), ref.mean(xq), **F64)
    torch.testing.assert_close(post.variance(xq), ref.variance(xq), **F64)


def test_gradients_flow_through_condition_and_prediction():
    d = 2
    x0, n0 = problem(d, N=4, seed=15)
    xq = randn(3, d, seed=16)

    def fn(x, nraw, ls, s2):
        post = GPIS(SquaredExponential(ls, s2)).condition(
            x, unit(nraw), point_noise=1e-2, normal_noise=1e-2
        )
        f, g, h = post.mean_grad_hess(xq)
        return (
            f.sum() + g.sum() + h.sum() + post.variance(xq).sum() + post.log_marginal_likelihood()
        )

    args = (
        x0.clone().requires_grad_(True),
        n0.clone().requires_grad_(True),
        torch.tensor(0.8, dtype=torch.float64, requires_grad=True),
        torch.tensor(1.2, dtype=torch.float64, requires_grad=True),
    )
    assert torch.autograd.gradcheck(fn, args, eps=1e-6, atol=1e-5)


def test_far_queries_return_prior():
    x, n = problem(3, N=10, seed=17)
    post = GPIS(SquaredExponential(0.5, 2.5), prior_mean=1.0).condition(x, n)
    far = torch.full((2, 3), 100.0, dtype=torch.float64)
    f, g, h = post.mean_grad_hess(far)
    torch.testing.assert_close(f, torch.ones(2, dtype=torch.float64))
    torch.testing.assert_close(g, torch.zeros(2, 3, dtype=torch.float64))
    torch.testing.assert_close(post.variance(far), torch.full((2,), 2.5, dtype=torch.float64))
    torch.testing.assert_close(
        post.grad_variance(far), torch.full((2, 3), 2.5 / 0.25, dtype=torch.float64)
    )


def test_duplicate_points_with_zero_noise_escalate_jitter():
    x = torch.tensor([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [1.0, 1e-12]], dtype=torch.float64)
    gp = GPIS(SquaredExponential(1.0, 1.0))
    with pytest.warns(NumericalWarning, match="jitter"):
        post = gp.condition(x, point_noise=0.0)
    f = post.mean(x)
    assert torch.isfinite(f).all()
    torch.testing.assert_close(f, torch.zeros(4, dtype=torch.float64), atol=1e-4, rtol=0)
    # near-duplicates with the default noise need no jitter at all
    with warnings.catch_warnings():
        warnings.simplefilter("error", NumericalWarning)
        gp.condition(x, unit(torch.ones_like(x)))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_follows_inputs_and_float32_tolerance(dtype):
    x, n = problem(3, N=20, seed=18)
    xq = randn(5, 3, seed=19)
    ref = GPIS(SquaredExponential(0.8, 1.0)).condition(x, n)
    post = GPIS(SquaredExponential(0.8, 1.0)).condition(x.to(dtype), n.to(dtype))
    f, g, h = post.mean_grad_hess(xq.to(dtype))
    assert f.dtype == g.dtype == h.dtype == dtype
    tol = {"atol": 2e-3, "rtol": 2e-3} if dtype == torch.float32 else F64
    torch.testing.assert_close(f.double(), ref.mean(xq), **tol)
    torch.testing.assert_close(post.variance(xq.to(dtype)).double(), ref.variance(xq), **tol)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    x, n = problem(3, N=30, seed=20)
    xq = randn(7, 3, seed=21)
    cpu = GPIS(SquaredExponential(0.8, 1.0)).condition(x, n)
    gpu = GPIS(SquaredExponential(0.8, 1.0)).condition(x.cuda(), n.cuda())
    f, g, h = gpu.mean_grad_hess(xq.cuda())
    assert f.device.type == "cuda"
    for a, b in zip((f, g, h), cpu.mean_grad_hess(xq), strict=True):
        torch.testing.assert_close(a.cpu(), b, **F64)
    torch.testing.assert_close(gpu.variance(xq.cuda()).cpu(), cpu.variance(xq), **F64)


# ------------------------------------------------------------------------------------------
# bad input
GP = GPIS(SquaredExponential(1.0, 1.0))


def test_bad_points():
    x, n = problem(3, N=4)
    with pytest.raises(InputDataError, match="points"):
        GP.condition(torch.where(torch.arange(4)[:, None] == 1, torch.nan, x))
    with pytest.raises(InputDataError, match="points"):
        GP.condition(x.index_fill(0, torch.tensor([0]), float("inf")))
    with pytest.raises(ShapeError, match="points"):
        GP.condition(torch.zeros(3, dtype=torch.float64))
    with pytest.raises(ShapeError, match="empty"):
        GP.condition(torch.zeros(0, 3, dtype=torch.float64))
    with pytest.raises(TypeError, match="points"):
        GP.condition(torch.zeros(4, 3, dtype=torch.long))


def test_bad_normals():
    x, n = problem(3, N=4)
    with pytest.raises(ShapeError, match="normals"):
        GP.condition(x, n[:3])
    with pytest.raises(InputDataError, match="unit length"):
        GP.condition(x, 2 * n)
    with pytest.raises(InputDataError, match="unit length"):
        GP.condition(x, torch.zeros_like(n))
    with pytest.raises(InputDataError, match="normals"):
        GP.condition(x, n.index_fill(0, torch.tensor([2]), float("nan")))
    with pytest.raises(DeviceDtypeError, match="normals"):
        GP.condition(x, n.float())
    with pytest.raises(DeviceDtypeError, match="normals"):
        GP.condition(x, n.to("meta"))
    with pytest.raises(ShapeError, match="normal_mask"):
        GP.condition(x, normal_mask=torch.ones(4, dtype=torch.bool))


def test_bad_noise_and_masks():
    x, n = problem(3, N=4)
    with pytest.raises(InputDataError, match="point_noise"):
        GP.condition(x, point_noise=-1e-3)
    with pytest.raises(InputDataError, match="point_noise"):
        GP.condition(x, point_noise=float("nan"))
    with pytest.raises(ShapeError, match="point_noise"):
        GP.condition(x, point_noise=torch.ones(5, dtype=torch.float64))
    with pytest.raises(InputDataError, match="normal_noise"):
        GP.condition(x, n, normal_noise=-1.0)
    with pytest.raises(InputDataError, match="symmetric"):
        GP.condition(
            x,
            n,
            normal_noise=torch.tensor([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]])
            .double()
            .expand(4, 3, 3),
        )
    with pytest.raises(InputDataError, match="semi-definite"):
        GP.condition(x, n, normal_noise=-torch.eye(3, dtype=torch.float64).expand(4, 3, 3))
    with pytest.raises(TypeError, match="mask"):
        GP.condition(x, mask=torch.ones(4))
    with pytest.raises(ShapeError, match="mask"):
        GP.condition(x, mask=torch.ones(5, dtype=torch.bool))
    with pytest.raises(InputDataError, match="normal_scale"):
        GP.condition(x, n, normal_scale=0.0)
    with pytest.raises(ShapeError, match="values"):
        GP.condition(x, values=torch.zeros(3, dtype=torch.float64))


def test_bad_queries_and_updates():
    x, n = problem(3, N=4)
    post = GP.condition(x, n)
    with pytest.raises(ShapeError, match="x"):
        post.mean(torch.zeros(2, 2, dtype=torch.float64))
    with pytest.raises(DeviceDtypeError, match="x"):
        post.mean(torch.zeros(2, 3))
    with pytest.raises(InputDataError, match="x"):
        post.variance(torch.full((2, 3), torch.nan, dtype=torch.float64))
    with pytest.raises(ShapeError, match="d=3"):
        post.update(torch.zeros(2, 2, dtype=torch.float64))
    with pytest.raises(TypeError, match="kernel"):
        GPIS("rbf")
    with pytest.raises(InputDataError, match="prior_mean"):
        GPIS(SquaredExponential(), prior_mean=float("nan"))


class Bowl(torch_gpis.Potential):
    """m(x) = c |x - x0|^2 - 1 with analytic derivatives (a shaped prior mean for tests)."""

    def __init__(self, x0, c=0.5):
        self.x0, self.c = x0, c

    dim = property(lambda self: self.x0.shape[-1])
    batch_shape = property(lambda self: self.x0.shape[:-1])
    dtype = property(lambda self: self.x0.dtype)
    device = property(lambda self: self.x0.device)

    def mean_grad_hess(self, x):
        r = x - self.x0
        eye = torch.eye(self.dim, dtype=x.dtype).expand(*r.shape[:-1], self.dim, self.dim)
        return self.c * r.square().sum(-1) - 1.0, 2 * self.c * r, 2 * self.c * eye


def test_shaped_prior_mean_matches_dense_and_autograd():
    d = 3
    x, n = problem(d, N=6, seed=40)
    prior = Bowl(torch.full((d,), 0.1, dtype=torch.float64))
    kernel = SquaredExponential(0.8, 1.0)
    post = GPIS(kernel, prior_mean=prior).condition(x, n, point_noise=1e-3, normal_noise=1e-2)
    K = kernel.cov(x, x, x, x) + torch.diag(
        torch.cat([torch.full((6,), 1e-3), torch.full((18,), 1e-2)]).double()
    )
    m, gm, _ = prior.mean_grad_hess(x)
    y = torch.cat([-m, (n - gm).flatten()])
    xq = randn(5, d, seed=41)
    ref = prior.mean(xq) + kernel.cov(xq, None, x, x) @ torch.linalg.solve(K, y)
    torch.testing.assert_close(post.mean(xq), ref, **F64)
    f, g, h = post.mean_grad_hess(xq)
    fa, ga, ha = autograd_grad_hess(post.mean, xq)
    torch.testing.assert_close(g, ga, **F64)
    torch.testing.assert_close(h, ha, atol=1e-8, rtol=1e-7)
    torch.testing.assert_close(post.mean_and_variance(xq)[0], f, **F64)
    # an update keeps using the shaped mean
    p2 = GPIS(kernel, prior).condition(x[:3], n[:3], point_noise=1e-3, normal_noise=1e-2)
    p2 = p2.update(x[3:], n[3:], point_noise=1e-3, normal_noise=1e-2)
    torch.testing.assert_close(p2.mean(xq), ref, atol=1e-8, rtol=0)


def test_shaped_prior_mean_keeps_long_object_solid():
    """A rod longer than the length scale: the constant bias turns its middle positive
    (hollow); a crude shaped prior mean (a sphere around the data) keeps it negative."""
    from torch_gpis.shapes import Box, Sphere

    half = torch.tensor([0.02, 0.02, 0.08], dtype=torch.float64)
    box = Box(torch.zeros(3, dtype=torch.float64), half)
    pts, nrm = box.sample_surface(150, generator=torch.Generator().manual_seed(0))
    kernel = SquaredExponential(length_scale=0.02, variance=1.0)
    kw = {"point_noise": 1e-6, "normal_noise": 1e-2, "normal_scale": 50.0}
    centre = torch.zeros(1, 3, dtype=torch.float64)
    hollow = GPIS(kernel, 1.0).condition(pts, nrm, **kw)
    assert float(hollow.mean(centre)) > 0  # the failure the remedy is for
    c = pts.mean(0)
    crude = Sphere(c, radius=float((pts - c).norm(dim=-1).mean()), decay=0.02)
    solid = GPIS(kernel, crude).condition(pts, nrm, **kw)
    assert float(solid.mean(centre)) < -0.5
    # the surface stays where it was observed as well as with the constant bias (3 mm inside
    # negative, 3 mm outside positive; the few misses sit at the box's sharp edges)
    for post in (hollow, solid):
        assert bool((post.mean(pts + 0.003 * nrm) > 0).all())
    inner = [float((p.mean(pts - 0.003 * nrm) < 0).double().mean()) for p in (hollow, solid)]
    assert inner[1] >= inner[0] >= 0.9


def _loo_reference(K: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Sum over rows of log N(y_i; mean, var) of the GP refitted without row i (dense)."""
    total = torch.zeros((), dtype=K.dtype)
    n = K.shape[-1]
    for i in range(n):
        keep = torch.arange(n) != i
        k = K[i, keep]
        sol = torch.linalg.solve(K[keep][:, keep], torch.stack([y[keep], k], -1))
        mean, var = k @ sol[:, 0], K[i, i] - k @ sol[:, 1]
        total = total - 0.5 * torch.log(2 * math.pi * var) - 0.5 * (y[i] - mean) ** 2 / var
    return total


@pytest.mark.parametrize("with_normals", [False, True])
def test_loo_log_predictive_equals_refitting_without_each_row(with_normals):
    d, N = 2, 6
    x, n = problem(d, N=N, seed=50)
    n = n if with_normals else None
    kernel = SquaredExponential(0.9, 1.1)
    noise = torch.linspace(1e-3, 4e-3, N, dtype=torch.float64)
    post = GPIS(kernel, 1.0).condition(x, n, point_noise=noise, normal_noise=2e-2, normal_scale=1.5)
    K = kernel.cov(x, x if n is not None else None, x, x if n is not None else None)
    rows = torch.cat([noise, torch.full((N * d,), 2e-2, dtype=torch.float64)])[: K.shape[-1]]
    y = torch.full((N,), -1.0, dtype=torch.float64)
    if n is not None:
        y = torch.cat([y, 1.5 * n.flatten()])
    ref = _loo_reference(K + torch.diag(rows), y)
    torch.testing.assert_close(post.loo_log_predictive(), ref, **F64)
    # padding rows add nothing, batched like the rest
    xp = torch.cat([x, randn(2, d, seed=51)]).expand(2, N + 2, d)
    mask = torch.ones(2, N + 2, dtype=torch.bool)
    mask[:, N:] = False
    npad = None if n is None else torch.cat([n, unit(randn(2, d, seed=52))]).expand(2, N + 2, d)
    noise_p = torch.cat([noise, torch.full((2,), 1e-3, dtype=torch.float64)])
    padded = GPIS(kernel, 1.0).condition(
        xp, npad, point_noise=noise_p, normal_noise=2e-2, normal_scale=1.5, mask=mask
    )
    torch.testing.assert_close(padded.loo_log_predictive(), ref.expand(2), **F64)
