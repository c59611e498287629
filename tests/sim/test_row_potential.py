import pytest
import torch

from torch_gpis import GPIS, Sphere, SquaredExponential
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.shapes import Box
from torch_gpis.sim.row_potential import RowPotential

D = torch.float64


def _posterior(n: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    p = torch.randn(1, n, 3, generator=g, dtype=D)
    p = 0.05 * p / p.norm(dim=-1, keepdim=True)
    kernel = SquaredExponential(
        length_scale=torch.tensor([0.03], dtype=D), variance=torch.tensor([1.0], dtype=D)
    )
    gp = GPIS(kernel, prior_mean=1.0)
    return gp.condition(p, p / 0.05, point_noise=1e-4, normal_noise=1e-2)


def test_each_row_is_its_member_alone_to_the_last_bit():
    a, b = _posterior(30, 0), _posterior(45, 1)
    rows = RowPotential([a, b])
    x = torch.randn(2, 7, 3, generator=torch.Generator().manual_seed(2), dtype=D) * 0.06
    for name in ("mean", "mean_and_grad", "mean_grad_hess", "variance"):
        got = getattr(rows, name)(x)
        for i, m in enumerate((a, b)):
            alone = getattr(m, name)(x[i : i + 1])
            if torch.is_tensor(alone):
                assert torch.equal(got[i : i + 1], alone), name
            else:
                assert all(torch.equal(u[i : i + 1], v) for u, v in zip(got, alone, strict=True))
    # a row replaced, a subset taken: the other rows' answers do not move
    c = _posterior(60, 3)
    swapped = rows.replaced(0, c)
    assert torch.equal(swapped.mean(x)[1], rows.mean(x)[1])
    assert torch.equal(swapped.take([1]).mean(x[1:]), b.mean(x[1:]))


def test_update_gives_each_row_only_its_masked_columns():
    a, b = _posterior(30, 0), _posterior(45, 1)
    g = torch.Generator().manual_seed(4)
    pts = torch.randn(2, 3, 3, generator=g, dtype=D) * 0.05
    nrm = pts / pts.norm(dim=-1, keepdim=True)
    mask = torch.tensor([[True, False, False], [True, True, True]])
    noise = torch.full((2, 1), 1e-4, dtype=D)
    new = RowPotential([a, b]).update(pts, nrm, mask=mask, point_noise=noise, normal_noise=noise)
    alone_a = a.update(pts[:1, :1], nrm[:1, :1], mask=mask[:1, :1], point_noise=noise[:1],
                       normal_noise=noise[:1])  # fmt: skip
    alone_b = b.update(pts[1:], nrm[1:], mask=mask[1:], point_noise=noise[1:],
                       normal_noise=noise[1:])  # fmt: skip
    x = torch.randn(2, 5, 3, generator=g, dtype=D) * 0.06
    assert torch.equal(new.mean(x)[0], alone_a.mean(x[:1])[0])
    assert torch.equal(new.mean(x)[1], alone_b.mean(x[1:])[0])
    # a row without new observations is the same object
    only_b = mask & torch.tensor([[False], [True]])
    untouched = RowPotential([a, b]).update(
        pts, nrm, mask=only_b, point_noise=noise, normal_noise=noise
    )
    assert untouched.members[0] is a


def test_parametric_rows_merge_per_class_with_the_bits_of_each_alone():
    def t(*v):
        return torch.tensor(v, dtype=D)

    shapes = [
        Sphere(t([0.5, 0.0, 0.1]), t(0.04)),
        Box(t([0.6, 0.1, 0.1]), t([0.03, 0.02, 0.05]), yaw=t(0.3)),
        Sphere(t([0.4, -0.1, 0.1]), t(0.03)),
    ]
    rows = RowPotential(shapes)
    x = torch.randn(3, 6, 3, generator=torch.Generator().manual_seed(5), dtype=D) * 0.1
    x = x + torch.tensor([0.5, 0.0, 0.1], dtype=D)
    f, g, h = rows.mean_grad_hess(x)
    for i, s in enumerate(shapes):
        fi, gi, hi = s.mean_grad_hess(x[i : i + 1])
        assert torch.equal(f[i : i + 1], fi) and torch.equal(g[i : i + 1], gi)
        assert torch.equal(h[i : i + 1], hi)


def test_bad_members_and_queries_name_the_problem():
    with pytest.raises(ShapeError, match="batch shape"):
        RowPotential([_posterior(10, 0), Sphere(torch.zeros(2, 3, dtype=D),
                                                torch.ones(2, dtype=D))])  # fmt: skip
    with pytest.raises(ShapeError, match="`x`"):
        RowPotential([_posterior(10, 0)]).mean(torch.zeros(2, 4, 3, dtype=D))
    with pytest.raises(ShapeError, match="mask"):
        RowPotential([_posterior(10, 0)]).update(torch.zeros(1, 2, 3, dtype=D))


def test_covariance_is_each_members_own_with_the_variance_on_its_diagonal():
    a, b = _posterior(30, 0), _posterior(45, 1)
    rows = RowPotential([a, b])
    x = torch.randn(2, 6, 3, generator=torch.Generator().manual_seed(5), dtype=D) * 0.06
    cov = rows.covariance(x)
    assert cov.shape == (2, 6, 6)
    for i, m in enumerate((a, b)):
        assert torch.equal(cov[i : i + 1], m.covariance(x[i : i + 1]))
    torch.testing.assert_close(cov.diagonal(dim1=-2, dim2=-1), rows.variance(x), atol=1e-12,
                               rtol=1e-9)  # fmt: skip
    with pytest.raises(ShapeError, match="`x`"):
        rows.covariance(x[:1])
    ball = Sphere(torch.zeros(1, 3, dtype=D), torch.tensor([0.05], dtype=D))
    with pytest.raises(InputDataError, match="covariance"):
        RowPotential([ball, ball]).covariance(x)
