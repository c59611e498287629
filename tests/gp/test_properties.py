"""Property-based tests of the public GP API (hypothesis): invariants on drawn problems."""

import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torch_gpis import GPIS, Matern52, SquaredExponential
from torch_gpis.errors import GPISError

SETTINGS = settings(
    max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None
)
F64 = torch.float64
KERNELS = {"se": SquaredExponential, "matern": Matern52}


@st.composite
def problems(draw, batch: tuple[int, ...] = ()):
    """A conditioning problem: points, normals (or None), noise and a kernel, float64."""
    d = draw(st.integers(1, 3))
    n = draw(st.integers(1, 7))
    seed = draw(st.integers(0, 2**31 - 1))
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(*batch, n, d, generator=g, dtype=F64)
    with_normals = draw(st.booleans())
    nrm = None
    if with_normals:
        nrm = torch.randn(*batch, n, d, generator=g, dtype=F64)
        nrm = nrm / nrm.norm(dim=-1, keepdim=True)
    kernel = KERNELS[draw(st.sampled_from(sorted(KERNELS)))](
        length_scale=draw(st.floats(0.3, 2.0)), variance=draw(st.floats(0.2, 3.0))
    )
    kw = {
        "point_noise": draw(st.floats(1e-4, 1e-1)),
        "normal_noise": draw(st.floats(1e-3, 1e-1)),
        "normal_scale": draw(st.floats(0.2, 5.0)),
    }
    xq = 1.5 * torch.randn(*batch, draw(st.integers(1, 6)), d, generator=g, dtype=F64)
    return kernel, x, nrm, kw, xq


def _all(post, xq):
    f, gr, h = post.mean_grad_hess(xq)
    return f, gr, h, post.variance(xq), post.grad_covariance(xq), post.log_marginal_likelihood()


@SETTINGS
@given(problems(batch=(2,)))
def test_covariance_is_symmetric_psd_and_variance_bounded(problem):
    kernel, x, nrm, kw, xq = problem
    post = GPIS(kernel).condition(x, nrm, **kw)
    cov = post.covariance(xq)
    s2 = kernel.prior_variance(xq)
    tol = 1e-9 * float(s2)
    torch.testing.assert_close(cov, cov.mT, atol=tol, rtol=0)
    assert float(torch.linalg.eigvalsh(0.5 * (cov + cov.mT)).min()) >= -tol
    var = post.variance(xq)
    torch.testing.assert_close(var, cov.diagonal(dim1=-2, dim2=-1).clamp_min(0.0), atol=tol, rtol=0)
    assert bool((var >= 0).all()) and bool((var <= s2 * (1 + 1e-12)).all())
    gcov = post.grad_covariance(xq)
    gvar = float(kernel.prior_grad_variance(xq))
    torch.testing.assert_close(gcov, gcov.mT, atol=1e-9 * gvar, rtol=0)
    ev = torch.linalg.eigvalsh(0.5 * (gcov + gcov.mT))
    assert float(ev.min()) >= -1e-9 * gvar and float(ev.max()) <= gvar * (1 + 1e-9)


@SETTINGS
@given(problems(), st.data())
def test_update_equals_condition_on_all_data(problem, data):
    kernel, x, nrm, kw, xq = problem
    n = x.shape[-2]
    if n < 2:
        x = torch.cat([x, x + 0.5])
        nrm = None if nrm is None else torch.cat([nrm, nrm])
        n = 2
    k = data.draw(st.integers(1, n - 1))
    gp = GPIS(kernel, prior_mean=data.draw(st.floats(-1.0, 2.0)))
    full = gp.condition(x, nrm, **kw)
    part = gp.condition(x[:k], None if nrm is None else nrm[:k], **kw)
    upd = part.update(x[k:], None if nrm is None else nrm[k:], **kw)
    for a, b in zip(_all(upd, xq), _all(full, xq), strict=True):
        torch.testing.assert_close(a, b, atol=1e-7, rtol=1e-6)


PAD_VALUES = st.sampled_from([math.nan, math.inf, -math.inf, 0.0, 1e6, -3.0])


@SETTINGS
@given(problems(), st.integers(1, 4), PAD_VALUES, st.data())
def test_padded_entries_never_change_a_result(problem, pads, pad_value, data):
    kernel, x, nrm, kw, xq = problem
    d = x.shape[-1]
    gp = GPIS(kernel)
    ref = gp.condition(x, nrm, **kw)
    # padding rows at random places, holding anything (NaN included)
    where = torch.tensor(data.draw(st.permutations(range(x.shape[-2] + pads))))
    real = where < x.shape[-2]
    xp = torch.full((real.shape[0], d), pad_value, dtype=F64)
    xp[real] = x[where[real]]
    np_ = None
    if nrm is not None:
        np_ = torch.full((real.shape[0], d), pad_value, dtype=F64)
        np_[real] = nrm[where[real]]
    padded = gp.condition(xp, np_, mask=real, **kw)
    for a, b in zip(_all(padded, xq), _all(ref, xq), strict=True):
        torch.testing.assert_close(a, b, atol=1e-8, rtol=1e-7)
        assert bool(torch.isfinite(a).all())


@SETTINGS
@given(problems(batch=(3,)))
def test_batch_equals_loop(problem):
    kernel, x, nrm, kw, xq = problem
    gp = GPIS(kernel)
    batched = _all(gp.condition(x, nrm, **kw), xq)
    for i in range(3):
        one = _all(gp.condition(x[i], None if nrm is None else nrm[i], **kw), xq[i])
        for a, b in zip(batched, one, strict=True):
            torch.testing.assert_close(a[i], b, atol=1e-8, rtol=1e-7)


def _bad_cases(x, n):
    """(description, call) pairs that must raise a GPISError."""
    gp = GPIS(SquaredExponential(0.5, 1.0))
    post = gp.condition(x, n)
    nan_x = x.clone()
    nan_x[0, 0] = math.nan
    inf_n = n.clone()
    inf_n[-1, -1] = math.inf
    return {
        "nan point": lambda: gp.condition(nan_x, n),
        "inf normal": lambda: gp.condition(x, inf_n),
        "non-unit normal": lambda: gp.condition(x, 2.0 * n),
        "normals shape": lambda: gp.condition(x, n[:-1]),
        "points 1-D": lambda: gp.condition(x[0]),
        "empty set": lambda: gp.condition(x[:0]),
        "integer points": lambda: gp.condition(x.long()),
        "dtype mismatch": lambda: gp.condition(x, n.float()),
        "device mismatch": lambda: gp.condition(x, n.to("meta")),
        "mask shape": lambda: gp.condition(x, n, mask=torch.ones(x.shape[0] + 1, dtype=torch.bool)),
        "mask dtype": lambda: gp.condition(x, n, mask=torch.ones(x.shape[0])),
        "negative noise": lambda: gp.condition(x, n, point_noise=-1e-3),
        "nan noise": lambda: gp.condition(x, n, normal_noise=math.nan),
        "zero normal scale": lambda: gp.condition(x, n, normal_scale=0.0),
        "negative length scale": lambda: SquaredExponential(length_scale=-0.5),
        "zero variance": lambda: Matern52(variance=0.0),
        "nan length scale": lambda: SquaredExponential(length_scale=math.nan),
        "kernel type": lambda: GPIS("rbf"),
        "nan prior mean": lambda: GPIS(SquaredExponential(), prior_mean=math.nan),
        "nan query": lambda: post.mean(torch.full((2, x.shape[-1]), math.nan, dtype=F64)),
        "query d": lambda: post.variance(torch.zeros(2, x.shape[-1] + 1, dtype=F64)),
        "query dtype": lambda: post.mean_grad_hess(torch.zeros(2, x.shape[-1])),
        "query device": lambda: post.mean(torch.zeros(2, x.shape[-1], dtype=F64, device="meta")),
        "update d": lambda: post.update(torch.zeros(1, x.shape[-1] + 1, dtype=F64)),
        "update nan": lambda: post.update(nan_x),
    }


BAD_CASES = sorted(_bad_cases(torch.eye(2, dtype=F64), torch.eye(2, dtype=F64)))


@pytest.mark.parametrize("name", BAD_CASES)
@settings(max_examples=3, deadline=None, database=None)
@given(d=st.integers(1, 3), n=st.integers(2, 6), seed=st.integers(0, 2**31 - 1))
def test_bad_inputs_raise_a_gpis_error(name, d, n, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, d, generator=g, dtype=F64)
    nrm = torch.randn(n, d, generator=g, dtype=F64)
    nrm = nrm / nrm.norm(dim=-1, keepdim=True)
    with pytest.raises(GPISError):
        out = _bad_cases(x, nrm)[name]()
        # reached only if nothing was raised: then at least no NaN may come back
        for t in out if isinstance(out, tuple) else (out,):
            if torch.is_tensor(t):
                assert bool(torch.isfinite(t).all()), name
