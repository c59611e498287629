"""Kernels and GPIS as nn.Modules; moving, saving and loading posteriors."""

import io

import pytest
import torch

from tests.helpers import TOL, randn
from torch_gpis import GPIS, Matern52, SquaredExponential, fit_shape
from torch_gpis.errors import InputDataError
from torch_gpis.gp.constraints import Interval, Positive
from torch_gpis.gp.gpis import Posterior

F64 = TOL[torch.float64]


def _unit(x):
    return x / x.norm(dim=-1, keepdim=True)


def _masked_posterior_with_update(kernel):
    """Batch of 2, padded and masked, with normals (some masked) and one update."""
    x = randn(2, 9, 3, seed=1)
    n = _unit(randn(2, 9, 3, seed=2))
    mask = torch.ones(2, 9, dtype=torch.bool)
    mask[1, 6:] = False
    x[1, 6:] = float("nan")  # padding may hold anything
    nmask = mask.clone()
    nmask[0, :2] = False
    post = GPIS(kernel, prior_mean=1.0).condition(
        x, n, mask=mask, normal_mask=nmask, point_noise=1e-3, normal_noise=1e-2
    )
    return post.update(randn(2, 3, 3, seed=3), _unit(randn(2, 3, 3, seed=4)))


def _predictions(post, xq):
    f, g, h = post.mean_grad_hess(xq)
    return f, g, h, post.variance(xq), post.grad_covariance(xq), post.log_marginal_likelihood()


def test_kernel_is_a_module_with_constrained_raw_parameters():
    k = SquaredExponential(length_scale=0.3, variance=torch.tensor([1.0, 2.0], dtype=torch.float64))
    assert isinstance(k, torch.nn.Module)
    names = dict(k.named_parameters())
    assert set(names) == {"raw_length_scale", "raw_variance"}
    assert not any(p.requires_grad for p in names.values())  # frozen until asked
    torch.testing.assert_close(k.length_scale, torch.tensor(0.3, dtype=torch.float64), **F64)
    assert k.batch_shape == (2,)
    # smooth constraints: the gradient never vanishes, also near a bound
    for con in (Positive(), Positive(lower=0.1), Positive(log=True), Interval(0.05, 5.0, log=True)):
        raw = torch.tensor([-30.0, 0.0, 30.0], dtype=torch.float64, requires_grad=True)
        (g,) = torch.autograd.grad(con.transform(raw).sum(), raw)
        assert bool((g > 0).all()) and bool((con.transform(raw) > con.lower).all())
        v = torch.tensor([0.2, 1.0, 3.0], dtype=torch.float64)
        torch.testing.assert_close(con.transform(con.inverse(v)), v, **F64)
    with pytest.raises(InputDataError, match="length_scale"):
        SquaredExponential(length_scale=9.0, length_scale_constraint=Interval(0.1, 5.0))
    with pytest.raises(InputDataError, match="variance"):
        Matern52(variance=0.0)


def test_kernel_learns_through_its_parameters():
    k = SquaredExponential(0.5, 1.0).requires_grad_()
    x = randn(4, 2, seed=5)
    k(x, x).sum().backward()
    assert k.raw_length_scale.grad is not None and float(k.raw_length_scale.grad) != 0


@pytest.mark.parametrize("cls", [SquaredExponential, Matern52])
def test_to_on_kernel_gpis_and_posterior(cls):
    k = cls(0.8, 1.3)
    k32 = k.copy_to(dtype=torch.float32)
    assert k32.dtype == torch.float32 and k.dtype == torch.float64
    gp = GPIS(cls(0.8, 1.3), prior_mean=torch.tensor(1.0, dtype=torch.float64))
    assert gp.to(torch.float32) is gp and gp.kernel.dtype == torch.float32
    assert gp.prior_mean.dtype == torch.float32
    post = _masked_posterior_with_update(k)
    xq = randn(2, 5, 3, seed=6)
    ref = _predictions(post, xq)
    moved = post.to(dtype=torch.float32)
    assert moved.dtype == torch.float32 and post.dtype == torch.float64
    for a, b in zip(_predictions(moved, xq.float()), ref, strict=True):
        assert a.dtype == torch.float32
        torch.testing.assert_close(a.double(), b, atol=5e-3, rtol=5e-3)
    for a, b in zip(_predictions(moved.to(dtype=torch.float64), xq), ref, strict=True):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("cls", [SquaredExponential, Matern52])
def test_posterior_round_trips_through_torch_save(cls):
    post = _masked_posterior_with_update(cls(0.8, torch.tensor([1.0, 1.5], dtype=torch.float64)))
    xq = randn(2, 5, 3, seed=7)
    ref = _predictions(post, xq)
    # state_dict: plain tensors, loads with the default weights_only=True
    buf = io.BytesIO()
    torch.save(post.state_dict(), buf)
    buf.seek(0)
    loaded = Posterior.from_state_dict(torch.load(buf))
    # pickling the object itself
    buf2 = io.BytesIO()
    torch.save(post, buf2)
    buf2.seek(0)
    pickled = torch.load(buf2, weights_only=False)
    for other in (loaded, pickled):
        assert type(other.kernel) is cls and other.batch_shape == post.batch_shape
        for a, b in zip(_predictions(other, xq), ref, strict=True):
            torch.testing.assert_close(a, b, atol=0, rtol=0)
        # and it keeps working: the same update on both gives the same posterior
        p, n = randn(2, 2, 3, seed=8), _unit(randn(2, 2, 3, seed=9))
        torch.testing.assert_close(other.update(p, n).mean(xq), post.update(p, n).mean(xq))


def test_estimator_posterior_with_ellipsoid_prior_round_trips():
    p = _unit(randn(40, 3, seed=10)) * torch.tensor([0.05, 0.03, 0.02], dtype=torch.float64)
    n = _unit(p / torch.tensor([0.05, 0.03, 0.02], dtype=torch.float64) ** 2)
    post = fit_shape(p, n, steps=5)
    buf = io.BytesIO()
    torch.save(post.state_dict(), buf)
    buf.seek(0)
    loaded = Posterior.from_state_dict(torch.load(buf))
    xq = 0.04 * randn(6, 3, seed=11)
    torch.testing.assert_close(loaded.mean_grad_hess(xq), post.mean_grad_hess(xq), atol=0, rtol=0)


def test_state_dict_keeps_raw_values_only_under_the_constraint_they_were_saved_with():
    """Raw hyperparameters come back bit for bit under the default constraint; saved under
    another one they do not map to the stored values and the values rebuild the kernel."""
    x, n = randn(8, 3, seed=20), _unit(randn(8, 3, seed=21))
    xq = randn(5, 3, seed=22)
    for con, exact in ((None, True), (Interval(0.1, 2.0, log=True), False)):
        kernel = SquaredExponential(0.7, 1.3, length_scale_constraint=con)
        post = GPIS(kernel).condition(x, n)
        state = post.state_dict()
        loaded = Posterior.from_state_dict(state)
        raw = loaded.kernel.raw_length_scale
        assert torch.equal(raw, state["kernel_raw"]["raw_length_scale"]) is exact
        assert loaded.kernel.length_scale_constraint == Positive()
        torch.testing.assert_close(loaded.kernel.length_scale, post.kernel.length_scale, **F64)
        torch.testing.assert_close(loaded.mean(xq), post.mean(xq), **F64)
