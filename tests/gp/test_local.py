import pytest
import torch

from tests.helpers import BATCH_SHAPES, DTYPES, TOL, autograd_grad_hess, randn, unit
from torch_gpis import GPIS, SquaredExponential
from torch_gpis.errors import DeviceDtypeError, InputDataError, ShapeError
from torch_gpis.gp.local import COARSE_DEEP_GROWTH, LocalGPIS
from torch_gpis.gp.partition import query_cells, smoothstep, thin

F64 = TOL[torch.float64]


def circle(N, batch=(), dtype=torch.float64, seed=0, radius=1.5):
    th = 6.283 * torch.rand(*batch, N, generator=torch.Generator().manual_seed(seed)).to(dtype)
    n = torch.stack([th.cos(), th.sin()], -1)
    return radius * n, n


def sphere(N, dtype=torch.float64, seed=0, radius=1.5):
    n = unit(randn(N, 3, seed=seed, dtype=dtype))
    return radius * n, n


def assert_matches(local, dense, xq, tol, hess=True):
    f, g, h = local.mean_grad_hess(xq)
    fd, gd, hd = dense.mean_grad_hess(xq)
    torch.testing.assert_close(f, fd, **tol)
    torch.testing.assert_close(g, gd, **tol)
    if hess:
        torch.testing.assert_close(h, hd, **tol)
    torch.testing.assert_close(local.variance(xq), dense.variance(xq), **tol)


def test_smoothstep_is_c2_partition():
    t = torch.linspace(-0.2, 1.2, 57, dtype=torch.float64)
    s, ds, d2s = smoothstep(t)
    s1, _, _ = smoothstep(1 - t)
    torch.testing.assert_close(s + s1, torch.ones_like(s), **F64)
    tt = t.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(smoothstep(tt)[0].sum(), tt, create_graph=True)
    (h,) = torch.autograd.grad(g.sum(), tt)
    torch.testing.assert_close(ds, g.detach(), **F64)
    torch.testing.assert_close(d2s, h, **F64)
    for end in (0.0, 1.0):  # value, slope and curvature meet the constant pieces
        e = torch.tensor([end], dtype=torch.float64)
        assert float(smoothstep(e)[1]) == 0.0 and float(smoothstep(e)[2]) == 0.0


@pytest.mark.parametrize("d", [1, 2, 3])
def test_cell_weights_sum_to_one_with_autograd_derivatives(d):
    x = 3.0 * randn(40, d, seed=d)
    cells, (w, g, h) = query_cells(x, 0.7, 0.3, 2)
    assert cells.shape == (40, 2**d, d)
    torch.testing.assert_close(w.sum(-1), torch.ones(40, dtype=torch.float64), **F64)
    torch.testing.assert_close(g.sum(-2), torch.zeros(40, d, dtype=torch.float64), **F64)
    # each combination's weight as a function of x (cells fixed at x's cells)
    for k in range(2**d):

        def wk(y, k=k):
            c, (ww,) = query_cells(y, 0.7, 0.3, 0)
            assert torch.equal(c, cells)
            return ww[:, k]

        _, ga, ha = autograd_grad_hess(wk, x)
        torch.testing.assert_close(g[:, k], ga, **F64)
        torch.testing.assert_close(h[:, k], ha, **F64)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_equals_dense_when_every_cell_sees_all_data(dtype, batch):
    # with an overlap larger than the data every expert is the dense posterior, and the
    # partition of unity must reproduce it exactly (value, gradient, Hessian, variance)
    x, n = circle(12, batch, dtype)
    mask = torch.rand(*batch, 12, generator=torch.Generator().manual_seed(3)) > 0.3
    x = torch.where(mask.unsqueeze(-1), x, torch.nan)  # padding may hold anything
    k = SquaredExponential(0.6, 1.3)
    # queries within 5.1 of every point: each cell serving them sees all data
    xq = 5.0 * torch.rand(*batch, 9, 2, generator=torch.Generator().manual_seed(5)).to(dtype) - 2.5
    # (no coarse level: it would count the data twice, once in it and once in the experts)
    loc = LocalGPIS(k, cell_size=1.0, overlap=5.2, coarse=False)
    loc = loc.condition(x, n, mask=mask, normal_scale=1.2)
    den = GPIS(k).condition(x, n, mask=mask, normal_scale=1.2)
    assert loc.num_cells > 4 * max(1, torch.Size(batch).numel())
    assert loc.batch_shape == torch.Size(batch) and loc.dim == 2
    assert loc.dtype == dtype and loc.device == x.device
    tol = {"atol": 1e-12, "rtol": 1e-10} if dtype == torch.float64 else TOL[dtype]
    assert_matches(loc, den, xq, tol)


@pytest.mark.parametrize("dtype", DTYPES)
def test_accuracy_against_dense_with_real_overlap(dtype):
    # a circle of radius 5 length scales, 300 points with normals, default cells (2 length
    # scales; experts see 3 beyond the region they serve, a third of the data each);
    # queries within two length scales of the curve
    ls, R = 0.2, 1.0
    th = torch.linspace(0, 6.283185307179586, 301, dtype=dtype)[:-1]
    n = torch.stack([th.cos(), th.sin()], -1)
    x = R * n
    k = SquaredExponential(ls, 1.0)
    loc = LocalGPIS(k).condition(x, n)
    den = GPIS(k).condition(x, n)
    g0 = torch.Generator().manual_seed(8)
    phi = 6.283 * torch.rand(400, generator=g0).to(dtype)
    t = (4 * torch.rand(400, 1, generator=g0).to(dtype) - 2) * ls
    xq = torch.stack([phi.cos(), phi.sin()], -1) * (R + t)
    f, g = loc.mean_and_grad(xq)
    fd, gd = den.mean_and_grad(xq)
    assert float((f - fd).abs().max()) < 2e-3
    rel = (g - gd).norm(dim=-1) / gd.norm(dim=-1)
    assert float(rel.quantile(0.99)) < 1e-2
    assert loc.num_cells > 20 and float(loc.cell_counts.double().mean()) < 0.5 * 300
    v, vd = loc.variance(xq), den.variance(xq)
    assert float((v - vd).abs().max()) < 1e-3
    # without the coarse level the same cells miss the dense posterior's far tail: the test can
    # tell, and the coarse level is what makes the small overlap work
    bare = LocalGPIS(k, coarse=False).condition(x, n)
    assert float((bare.mean(xq) - fd).abs().max()) > 2e-3


@pytest.mark.parametrize("dtype", DTYPES)
def test_local_coarse_levels_batched_with_masks_against_dense(dtype):
    # coarse_dense_max forces a local coarse level (its own coarse level dense): the chain used
    # beyond ~2000 observations, here on two padded, masked objects of different sizes
    ls = 0.2
    th = torch.linspace(0, 6.283185307179586, 401, dtype=dtype)[:-1]
    n = torch.stack([th.cos(), th.sin()], -1)
    x = torch.stack([n * 1.0, n * torch.tensor([1.3, 0.8], dtype=dtype)])
    n2 = torch.stack([n, unit(n / torch.tensor([1.3, 0.8], dtype=dtype))])
    mask = torch.ones(2, 400, dtype=torch.bool)
    mask[1, 1::3] = False
    k = SquaredExponential(ls, 1.0)
    loc = LocalGPIS(k, coarse_dense_max=40).condition(x, n2, mask=mask)
    assert isinstance(loc.coarse, type(loc)) and not isinstance(loc.coarse.coarse, type(loc))
    g0 = torch.Generator().manual_seed(3)
    u = torch.randint(0, 400, (2, 300), generator=g0)
    t = (4 * torch.rand(2, 300, 1, generator=g0).to(dtype) - 2) * ls
    b = torch.arange(2).unsqueeze(-1)
    xq = x[b, u] + t * n2[b, u]
    f, g = loc.mean_and_grad(xq)
    for i in range(2):
        den = GPIS(k).condition(x[i, mask[i]], n2[i, mask[i]])
        fd, gd = den.mean_and_grad(xq[i])
        assert float((f[i] - fd).abs().max()) < 2e-3
        rel = (g[i] - gd).norm(dim=-1) / gd.norm(dim=-1)
        assert float(rel.quantile(0.99)) < 1e-2
        v, vd = loc.variance(xq[i : i + 1].expand(2, -1, -1))[i], den.variance(xq[i])
        # variances given subsets of the data bound the dense one from above (prior 1)
        assert float((vd - v).max()) < 1e-6 and float((v - vd).max()) < 2e-3


def test_batched_equals_loop_with_masks_and_batched_hyperparameters():
    x, n = circle(30, (3,))
    mask = torch.ones(3, 30, dtype=torch.bool)
    mask[1, 20:] = False
    mask[2, 5:9] = False
    ls = torch.tensor([0.4, 0.5, 0.6], dtype=torch.float64)
    pm = torch.tensor([1.0, 0.8, 1.2], dtype=torch.float64)
    k = SquaredExponential(ls, torch.tensor([1.0, 1.1, 0.9], dtype=torch.float64))
    xq = 2 * randn(3, 11, 2, seed=2)
    kw = {"cell_size": 0.6, "overlap": 0.8, "coarse_spacing": 0.3}
    loc = LocalGPIS(k, prior_mean=pm, **kw).condition(x, n, mask=mask)
    f, g, h = loc.mean_grad_hess(xq)
    v = loc.variance(xq)
    for b in range(3):
        kb = SquaredExponential(float(ls[b]), float(k.variance[b]))
        m = mask[b]
        one = LocalGPIS(kb, prior_mean=float(pm[b]), **kw).condition(x[b, m], n[b, m])
        fb, gb, hb = one.mean_grad_hess(xq[b])
        torch.testing.assert_close(f[b], fb, **F64)
        torch.testing.assert_close(g[b], gb, **F64)
        torch.testing.assert_close(h[b], hb, **F64)
        torch.testing.assert_close(v[b], one.variance(xq[b]), **F64)


@pytest.mark.parametrize("d", [1, 2, 3])
def test_blend_gradient_and_hessian_match_autograd(d):
    x = randn(25, d, seed=d)
    n = unit(randn(25, d, seed=d + 10))
    loc = LocalGPIS(SquaredExponential(0.5), cell_size=0.5, overlap=0.4).condition(x, n)
    xq = 1.5 * randn(30, d, seed=d + 20)
    f, g, h = loc.mean_grad_hess(xq)
    fa, ga, ha = autograd_grad_hess(loc.mean, xq)
    torch.testing.assert_close(f, fa, **F64)
    torch.testing.assert_close(g, ga, **F64)
    torch.testing.assert_close(h, ha, **F64)
    f1, g1 = loc.mean_and_grad(xq)
    torch.testing.assert_close(f1, f, **F64)
    torch.testing.assert_close(g1, g, **F64)


def test_continuous_across_cell_faces_and_ramp_ends():
    # a small overlap makes neighbouring experts disagree (and some neighbours are the bare
    # prior), so the blend is steep; still value, gradient and Hessian change by O(eps) across
    # a face and the ends of its ramp: shrinking the step 100x shrinks every jump ~100x
    x, n = circle(60)
    c, b = 0.6, 0.15
    loc = LocalGPIS(SquaredExponential(0.4), cell_size=c, overlap=0.3, blend=b, coarse=False)
    loc = loc.condition(x, n)
    y = torch.linspace(-1.4, 1.4, 15, dtype=torch.float64)

    def jumps(x0, eps):
        lo = torch.stack([torch.full_like(y, x0 - eps), y], -1)
        hi = torch.stack([torch.full_like(y, x0 + eps), y], -1)
        return [
            float((a - b).abs().max())
            for a, b in zip(*map(loc.mean_grad_hess, (lo, hi)), strict=True)
        ]

    for x0 in (c, c - b, c + b, -2 * c, -2 * c + b):
        big, small = jumps(x0, 1e-6), jumps(x0, 1e-8)
        assert max(big) > 1e-7  # the field does vary here
        for j1, j2 in zip(big, small, strict=True):
            assert j2 <= 0.03 * j1 + 1e-10
    # ... while the experts themselves disagree: the blend is not the dense posterior
    dense = GPIS(SquaredExponential(0.4)).condition(x, n)
    q = torch.stack([torch.full_like(y, c), y], -1)
    assert float((loc.mean_grad_hess(q)[2] - dense.mean_grad_hess(q)[2]).abs().max()) > 1e-3


@pytest.mark.parametrize("batch", [(), (2,)])
def test_update_equals_conditioning_on_all(batch):
    x, n = circle(40, batch, seed=4)
    k = SquaredExponential(0.4)
    model = LocalGPIS(k, cell_size=0.5, overlap=0.6, coarse=False)
    pn = torch.full(batch + (40,), 2e-4, dtype=torch.float64)
    full = model.condition(x, n, point_noise=pn)
    # new points reach into cells that did not exist before (the far side of the circle)
    part = model.condition(x[..., :25, :], n[..., :25, :], point_noise=pn[..., :25])
    up = part.update(x[..., 25:, :], n[..., 25:, :], point_noise=pn[..., 25:])
    assert up.num_cells == full.num_cells > part.num_cells
    # only the touched cells were conditioned again: the untouched ones share the old groups
    assert all(a is b for a, b in zip(up.groups, part.groups, strict=False)) and len(
        up.groups
    ) > len(part.groups)
    xq = 2 * randn(*batch, 13, 2, seed=9)
    assert_matches(up, full, xq, {"atol": 1e-10, "rtol": 1e-8})
    # a masked update changes nothing
    none = part.update(x[..., 25:, :], n[..., 25:, :], mask=torch.zeros(15, dtype=torch.bool))
    torch.testing.assert_close(none.mean(xq), part.mean(xq), **F64)


@pytest.mark.parametrize("coarse", [False, True])
def test_batched_potential_prior_and_value_only_update_against_dense(coarse):
    # a prior mean per object (as the camera GP's fitted ellipsoids) and a free-space update
    # without normals; the overlap covers all data, so the blend must be the dense posterior
    from torch_gpis.shapes import Sphere

    x, n = circle(30, (2,), seed=11)
    prior = Sphere(torch.zeros(2, 2, dtype=torch.float64), torch.tensor([1.2, 1.7]).double())
    k = SquaredExponential(0.5)
    xq = 4 * torch.rand(2, 15, 2, generator=torch.Generator().manual_seed(13)).double() - 2
    loc = LocalGPIS(k, prior_mean=prior, cell_size=1.0, overlap=4.5, coarse=coarse)
    loc = loc.condition(x, n, point_noise=1e-2)
    den = GPIS(k, prior_mean=prior).condition(x, n, point_noise=1e-2)
    # with a coarse level the experts see all data too: its observations enter once (their
    # residuals are taken as zero), so the blend is still the dense posterior
    assert_matches(loc, den, xq, {"atol": 1e-8, "rtol": 1e-6})
    p = 2.0 * unit(randn(2, 4, 2, seed=14))  # within every expert's reach
    v = torch.full((2, 4), 0.4, dtype=torch.float64)
    assert_matches(
        loc.update(p, None, values=v, point_noise=0.05),
        den.update(p, None, values=v, point_noise=0.05),
        xq,
        {"atol": 1e-8, "rtol": 1e-6},
    )
    with pytest.raises(ShapeError, match="prior_mean"):
        LocalGPIS(k, prior_mean=prior).condition(x[None].expand(3, 2, 30, 2))


def test_prior_far_away_and_for_fully_masked_objects():
    x, n = circle(20, (2,))
    mask = torch.ones(2, 20, dtype=torch.bool)
    mask[1] = False
    k = SquaredExponential(0.3, 0.7)
    loc = LocalGPIS(k, prior_mean=1.0).condition(x, n, mask=mask)
    far = torch.tensor([[[30.0, 0.0], [1.2, 0.1]]], dtype=torch.float64).expand(2, 2, 2)
    f, g, h = loc.mean_grad_hess(far)
    torch.testing.assert_close(f[0, 0], torch.tensor(1.0, dtype=torch.float64))
    torch.testing.assert_close(f[1], torch.ones(2, dtype=torch.float64))
    assert float(g[1].abs().max()) == 0.0 and float(h[1].abs().max()) == 0.0
    torch.testing.assert_close(loc.variance(far)[1], torch.full((2,), 0.7, dtype=torch.float64))
    assert float((f[0, 1] - 1.0).abs()) > 0.1  # just inside the circle the data matter


def test_without_normals_values_and_full_noise():
    x, n = circle(25, seed=2)
    vals = 0.1 * randn(25, seed=3)
    Sg = (1e-3 * torch.eye(2, dtype=torch.float64)).expand(25, 2, 2)
    k = SquaredExponential(0.5)
    xq = 2 * randn(7, 2, seed=4)
    for kw in ({"values": vals}, {"normals": n, "normal_noise": Sg}):
        loc = LocalGPIS(k, cell_size=1.0, overlap=9.0, coarse=False).condition(x, **kw)
        assert_matches(loc, GPIS(k).condition(x, **kw), xq, {"atol": 1e-10, "rtol": 1e-8})


def test_bad_input_names_the_argument():
    k = SquaredExponential(0.5)
    x, n = circle(10)
    with pytest.raises(InputDataError, match="cell_size"):
        LocalGPIS(k, cell_size=-1.0)
    with pytest.raises(InputDataError, match="blend"):
        LocalGPIS(k, cell_size=1.0, blend=0.6)
    with pytest.raises(InputDataError, match="overlap"):
        LocalGPIS(k, overlap=float("nan"))
    with pytest.raises(InputDataError, match="coarse_spacing"):
        LocalGPIS(k, coarse_spacing=0.0)
    with pytest.raises(InputDataError, match="coarse_dense_max"):
        LocalGPIS(k, coarse_dense_max=0)
    with pytest.raises(TypeError, match="kernel"):
        LocalGPIS("rbf")
    model = LocalGPIS(k)
    with pytest.raises(ShapeError, match="points"):
        model.condition(x[0])
    with pytest.raises(ShapeError, match="normals"):
        model.condition(x, n[:5])
    bad = x.clone()
    bad[3, 0] = torch.nan
    with pytest.raises(InputDataError, match="points"):
        model.condition(bad, n)
    with pytest.raises(InputDataError, match="normals"):
        model.condition(x, 2 * n)
    with pytest.raises(DeviceDtypeError, match="normals"):
        model.condition(x, n.float())
    post = model.condition(x, n)
    with pytest.raises(ShapeError, match="x"):
        post.mean(torch.zeros(4, 3, dtype=torch.float64))
    with pytest.raises(DeviceDtypeError, match="x"):
        post.mean(torch.zeros(4, 2))
    with pytest.raises(ShapeError, match="normals"):
        LocalGPIS(k).condition(x).update(x[:2], n[:2])
    with pytest.raises(TypeError, match="keyword"):
        post.update(x[:2], n[:2], noise=1.0)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("dtype", DTYPES)
def test_cuda_matches_cpu_and_dense(dtype):
    x, n = circle(40, (2,), dtype)
    k = SquaredExponential(0.4)
    xq = 2 * randn(2, 17, 2, seed=1, dtype=dtype)
    cpu = LocalGPIS(k, cell_size=0.5, overlap=0.6).condition(x, n)
    gpu = LocalGPIS(k, cell_size=0.5, overlap=0.6).condition(x.cuda(), n.cuda())
    assert gpu.device.type == "cuda"
    out = gpu.mean_grad_hess(xq.cuda())
    assert all(t.device.type == "cuda" for t in out)
    tol = {"atol": 1e-10, "rtol": 1e-8} if dtype == torch.float64 else TOL[dtype]
    for a, b in zip(out, cpu.mean_grad_hess(xq), strict=True):
        torch.testing.assert_close(a.cpu(), b, **tol)
    torch.testing.assert_close(gpu.variance(xq.cuda()).cpu(), cpu.variance(xq), **tol)
    up = gpu.update(x[:, :3].cuda() * 1.1, n[:, :3].cuda())
    torch.testing.assert_close(
        up.mean(xq.cuda()).cpu(), cpu.update(x[:, :3] * 1.1, n[:, :3]).mean(xq), **tol
    )
    exact = LocalGPIS(k, cell_size=0.5, overlap=0.6, coarse=False)
    up = exact.condition(x.cuda(), n.cuda()).update(x[:, :3].cuda() * 1.1, n[:, :3].cuda())
    torch.testing.assert_close(
        up.mean(xq.cuda()).cpu(),
        LocalGPIS(k, cell_size=0.5, overlap=0.6, coarse=False)
        .condition(torch.cat([x, x[:, :3] * 1.1], 1), torch.cat([n, n[:, :3]], 1))
        .mean(xq),
        **tol,
    )
    dense = GPIS(k, prior_mean=1.0).condition(x.cuda(), n.cuda())
    wide = LocalGPIS(k, cell_size=0.5, overlap=10.0, coarse=False).condition(x.cuda(), n.cuda())
    torch.testing.assert_close(wide.mean(xq.cuda()), dense.mean(xq.cuda()), **tol)


def test_local_deep_coarse_levels_against_dense():
    # three local coarse levels over a dense top: the second and third have the deeper levels'
    # geometry (cells, ramps and overlap COARSE_DEEP_GROWTH times the level above)
    ls = 0.2
    th = torch.linspace(0, 6.283185307179586, 801, dtype=torch.float64)[:-1]
    n = torch.stack([th.cos(), th.sin()], -1)
    x = 1.5 * n * torch.tensor([1.3, 0.8], dtype=torch.float64)
    n = unit(n / torch.tensor([1.3, 0.8], dtype=torch.float64))
    k = SquaredExponential(ls, 1.0)
    loc = LocalGPIS(k, coarse_dense_max=25).condition(x, n)
    c1, c2 = loc.coarse, loc.coarse.coarse
    assert isinstance(c1, type(loc)) and isinstance(c2, type(loc))
    assert isinstance(c2.coarse, type(loc)) and not isinstance(c2.coarse.coarse, type(loc))
    assert c2.model.cell_size == pytest.approx(COARSE_DEEP_GROWTH * c1.model.cell_size)
    assert c2.model.overlap == pytest.approx(COARSE_DEEP_GROWTH * c1.model.overlap)
    assert c2.num_cells > 1  # cells smaller than the object: the level is really local
    g0 = torch.Generator().manual_seed(5)
    u = torch.randint(0, 800, (400,), generator=g0)
    t = (4 * torch.rand(400, 1, generator=g0, dtype=torch.float64) - 2) * ls
    xq = x[u] + t * n[u]
    f, g = loc.mean_and_grad(xq)
    fd, gd = GPIS(k).condition(x, n).mean_and_grad(xq)
    assert float((f - fd).abs().max()) < 2e-3
    rel = (g - gd).norm(dim=-1) / gd.norm(dim=-1)
    # 1.9e-4 here; keeping the first coarse level's geometry on the deeper levels (growth 1)
    # misses their far field and gives 7.9e-3
    assert float(rel.quantile(0.99)) < 2e-3


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("dtype", DTYPES)
def test_cuda_coarse_chain_matches_cpu(dtype):
    # the thinning, a local coarse level over a dense one, masks and a batch, on the GPU
    x, n = circle(120, (2,), dtype, seed=3)
    mask = torch.ones(2, 120, dtype=torch.bool)
    mask[1, 80:] = False
    k = SquaredExponential(0.3)
    xq = 2 * randn(2, 23, 2, seed=4, dtype=dtype)
    model = LocalGPIS(k, coarse_dense_max=8)
    cpu = model.condition(x, n, mask=mask)
    gpu = model.condition(x.cuda(), n.cuda(), mask=mask.cuda())
    assert gpu.coarse.coarse.device.type == "cuda"
    tol = {"atol": 1e-10, "rtol": 1e-8} if dtype == torch.float64 else TOL[dtype]
    for a, b in zip(gpu.mean_grad_hess(xq.cuda()), cpu.mean_grad_hess(xq), strict=True):
        assert a.device.type == "cuda"
        torch.testing.assert_close(a.cpu(), b, **tol)
    torch.testing.assert_close(gpu.variance(xq.cuda()).cpu(), cpu.variance(xq), **tol)
    keep = thin(x.cuda(), mask.cuda(), 0.2)
    assert keep.device.type == "cuda" and torch.equal(keep.cpu(), thin(x, mask, 0.2))


def test_thin_keeps_one_point_per_cube_nearest_its_centre():
    x = 3 * torch.rand(2, 400, 3, generator=torch.Generator().manual_seed(0)).double()
    mask = torch.rand(2, 400, generator=torch.Generator().manual_seed(1)) > 0.2
    h = 0.7
    keep = thin(x, mask, h)
    assert not bool((keep & ~mask).any())
    for b in range(2):
        cube = torch.floor(x[b] / h).long()
        dist = (x[b] - (cube + 0.5) * h).norm(dim=-1)
        for c in torch.unique(cube[mask[b]], dim=0):
            inside = (cube == c).all(-1) & mask[b]
            kept = inside & keep[b]
            assert int(kept.sum()) == 1  # exactly one per occupied cube
            assert float(dist[kept]) == float(dist[inside].min())
    assert not bool(thin(x, torch.zeros_like(mask), h).any())


def test_coarse_level_update_keeps_it_and_stays_accurate_where_it_saw_data():
    # an update keeps the coarse level (the prior mean fixed at condition time): densifying a
    # scanned region stays as accurate as conditioning on all; an update confined to an arc
    # rebuilds only the cells there
    ls = 0.2
    th = torch.linspace(0, 6.283185307179586, 301, dtype=torch.float64)[:-1]
    n = torch.stack([th.cos(), th.sin()], -1)
    x = n.clone()
    k = SquaredExponential(ls)
    part = LocalGPIS(k).condition(x[::2], n[::2])
    up = part.update(x[1::2], n[1::2])
    assert up.coarse is part.coarse
    xq = n[::7, None] * (1 + ls * torch.linspace(-2, 2, 43, dtype=torch.float64)[:, None])
    xq = xq.reshape(-1, 2)
    f, g = up.mean_and_grad(xq)
    fd, gd = GPIS(k).condition(x, n).mean_and_grad(xq)
    assert float((f - fd).abs().max()) < 2e-3
    assert float(((g - gd).norm(dim=-1) / gd.norm(dim=-1)).quantile(0.99)) < 1e-2
    arc = part.update(x[1:40:2], n[1:40:2])
    shared = sum(a is b for a, b in zip(arc.groups, part.groups, strict=False))
    assert shared == len(part.groups) and len(arc.groups) > len(part.groups)
    assert int(arc.cell_counts.sum()) > int(part.cell_counts.sum())


def test_cache_budget_bounds_the_kept_factors_without_changing_results():
    x, n = circle(50, seed=6)
    k = SquaredExponential(0.4)
    xq = 2 * randn(20, 2, seed=11)
    keep = LocalGPIS(k, cache_bytes=None).condition(x, n)
    none = LocalGPIS(k, cache_bytes=0).condition(x, n)
    small = LocalGPIS(k, cache_bytes=keep.groups[0].nbytes).condition(x, n)
    ref = keep.mean_grad_hess(xq)
    for post in (none, small):
        for a, b in zip(post.mean_grad_hess(xq), ref, strict=True):
            torch.testing.assert_close(a, b, **F64)
    used = sum(g.post is not None for g in keep.groups)  # groups some query needed
    assert used > 2
    assert all(g.post is None for g in none.groups)
    kept = [g for g in small.groups if g.post is not None]
    assert 1 <= len(kept) < used and sum(g.nbytes for g in kept) <= keep.groups[0].nbytes
    with pytest.raises(InputDataError, match="cache_bytes"):
        LocalGPIS(k, cache_bytes=-1)


def test_shaped_prior_mean_and_all_masked_batch():
    from torch_gpis.shapes import Sphere

    x, n = circle(30, seed=7)
    prior = Sphere(torch.zeros(2, dtype=torch.float64), 1.4)
    k = SquaredExponential(0.3)
    xq = 4 * torch.rand(15, 2, generator=torch.Generator().manual_seed(12)).double() - 2
    loc = LocalGPIS(k, prior_mean=prior, cell_size=1.0, overlap=4.5, coarse=False)
    loc = loc.condition(x, n)
    den = GPIS(k, prior_mean=prior).condition(x, n)
    for a, b in zip(loc.mean_grad_hess(xq), den.mean_grad_hess(xq), strict=True):
        torch.testing.assert_close(a, b, **F64)
    far = torch.tensor([[9.0, 0.0]], dtype=torch.float64)  # no expert: the shaped prior itself
    torch.testing.assert_close(loc.mean(far), prior.mean(far), **F64)
    none = LocalGPIS(k).condition(x, n, mask=torch.zeros(30, dtype=torch.bool))
    assert none.num_cells == 0
    torch.testing.assert_close(none.mean(xq), torch.ones(15, dtype=torch.float64))
    torch.testing.assert_close(none.variance(xq), torch.ones(15, dtype=torch.float64))
