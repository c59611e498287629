import pytest
import torch

from tests.helpers import randn
from torch_gpis import GPIS, SquaredExponential, fit_hyperparameters
from torch_gpis.errors import InputDataError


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
    res = fit_hyperparameters(
        x, values=y, length_scale=0.5, variance=0.5, point_noise=1e-2, steps=80, lr=0.1
    )
    assert res.length_scale.shape == (2,)
    torch.testing.assert_close(res.length_scale, ls_true, rtol=0.2, atol=0)
    assert res.history[-1] < res.history[0]
    assert float(res.point_noise.max()) < 1e-2
    # the fitted posterior is the GP with those hyperparameters
    ref = GPIS(SquaredExponential(res.length_scale, res.variance)).condition(
        x, values=y, point_noise=res.point_noise.unsqueeze(-1)
    )
    xq = randn(2, 5, 2, seed=3).abs()
    torch.testing.assert_close(res.posterior.mean(xq), ref.mean(xq))


def test_fit_with_normals_increases_likelihood():
    pts = randn(40, 3, seed=4)
    pts = pts / pts.norm(dim=-1, keepdim=True)
    res = fit_hyperparameters(pts, pts, length_scale=2.0, steps=60)
    start = GPIS(SquaredExponential(2.0, 1.0)).condition(
        pts, pts, point_noise=1e-3, normal_noise=1e-2
    )
    assert float(res.posterior.log_marginal_likelihood()) > float(start.log_marginal_likelihood())
    assert torch.isfinite(res.normal_noise).all()


def test_fit_bad_arguments():
    x = randn(5, 2)
    with pytest.raises(InputDataError, match="length_scale"):
        fit_hyperparameters(x, length_scale=-1.0)
    with pytest.raises(ValueError, match="steps"):
        fit_hyperparameters(x, steps=-1)
