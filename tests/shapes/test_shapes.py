import math

import pytest
import torch

from tests.helpers import DTYPES, TOL, autograd_grad_hess, gen
from torch_gpis.errors import DeviceDtypeError, InputDataError, NumericalWarning, ShapeError
from torch_gpis.potential import Potential
from torch_gpis.shapes import Box, Cylinder, RandomShape, Sphere

F64 = torch.float64


def _shapes(dtype):
    """A batch of two of each parametric shape, with centres and rotations that matter."""
    c3 = torch.tensor([[0.1, -0.05, 0.2], [0.0, 0.3, 0.05]], dtype=dtype)
    yaw = torch.tensor([0.3, -1.1], dtype=dtype)
    return {
        "sphere3": Sphere(c3, torch.tensor([0.05, 0.08], dtype=dtype)),
        "sphere2": Sphere(c3[:, :2], torch.tensor([0.05, 0.08], dtype=dtype)),
        "box3": Box(c3, torch.tensor([[0.05, 0.03, 0.02], [0.04, 0.04, 0.06]], dtype=dtype), yaw),
        "box2": Box(c3[:, :2], torch.tensor([[0.05, 0.03], [0.04, 0.02]], dtype=dtype), yaw),
        "box4": Box(torch.zeros(2, 4, dtype=dtype), torch.full((2, 4), 0.05, dtype=dtype)),
        "cylinder": Cylinder(
            c3,
            torch.tensor([0.03, 0.05], dtype=dtype),
            torch.tensor([0.06, 0.02], dtype=dtype),
            yaw,
        ),
    }


def _queries(shape, dtype, m=40, seed=0):
    """Points around each object, from inside to ~0.2 m outside."""
    x = torch.randn(2, m, shape.dim, generator=gen(seed), dtype=F64) * 0.08
    return (x + shape.center.to(F64).unsqueeze(-2)).to(dtype)


@pytest.mark.parametrize("name", list(_shapes(F64)))
def test_derivatives_match_autograd(name):
    shape = _shapes(F64)[name]
    x = _queries(shape, F64)
    f, g, h = shape.mean_grad_hess(x)
    fa, ga, ha = autograd_grad_hess(shape.mean, x)
    torch.testing.assert_close(f, fa, **TOL[F64])
    torch.testing.assert_close(g, ga, atol=1e-9, rtol=1e-8)
    torch.testing.assert_close(h, ha, atol=1e-7, rtol=1e-8)
    f2, g2 = shape.mean_and_grad(x)
    torch.testing.assert_close(f2, f)
    torch.testing.assert_close(g2, g)
    assert isinstance(shape, Potential)


@pytest.mark.parametrize("dtype", DTYPES)
def test_float32_matches_float64(dtype):
    for name, s64 in _shapes(F64).items():
        s = _shapes(dtype)[name]
        x = _queries(s64, F64)
        f, g, h = s.mean_grad_hess(x.to(dtype))
        assert f.dtype == dtype and h.dtype == dtype
        f64, g64, h64 = s64.mean_grad_hess(x)
        # Relative to the scale of each quantity (the Hessian reaches ~1e3 at rounded edges).
        torch.testing.assert_close(f.double(), f64, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(g.double(), g64, atol=1e-3, rtol=1e-4)
        torch.testing.assert_close(h.double(), h64, atol=0.5, rtol=1e-3)


@pytest.mark.parametrize("name", list(_shapes(F64)))
def test_surface_samples_lie_on_true_surface(name):
    shape = _shapes(F64)[name]
    p, n = shape.sample_surface(400, generator=gen(1))
    assert p.shape == (2, 400, shape.dim) and n.shape == p.shape
    torch.testing.assert_close(shape.signed_distance(p), torch.zeros(2, 400, dtype=F64))
    torch.testing.assert_close(n.norm(dim=-1), torch.ones(2, 400, dtype=F64))
    # Stepping along the normal moves outside by exactly that much (away from edges).
    sd_out = shape.signed_distance(p + 1e-3 * n)
    assert bool((sd_out > 0).all())
    assert float((sd_out - 1e-3).abs().median()) < 1e-12


def test_sphere_zero_set_and_gradient_magnitude():
    c = torch.tensor([[0.1, 0.2, 0.3]], dtype=F64)
    s = Sphere(c, torch.tensor([0.05], dtype=F64), decay=0.1)
    u = torch.nn.functional.normalize(torch.randn(1, 30, 3, generator=gen(2), dtype=F64), dim=-1)
    f, g = s.mean_and_grad(c.unsqueeze(-2) + 0.05 * u)
    torch.testing.assert_close(f, torch.zeros_like(f), atol=1e-14, rtol=0)
    # |grad f| on the surface = |grad s| / decay with |grad s| = r / sqrt(r^2 + (0.1 r)^2).
    torch.testing.assert_close(g, u * (10 / math.sqrt(1.01)))
    # Inside negative, far away -> 1.
    assert float(s.mean(c.unsqueeze(-2))) < 0
    far = s.mean(c.unsqueeze(-2) + torch.tensor([[[3.0, 0, 0]]], dtype=F64))
    torch.testing.assert_close(far, torch.ones_like(far), atol=1e-12, rtol=0)
    # Signed distance is the Euclidean one.
    torch.testing.assert_close(s.signed_distance(c.unsqueeze(-2) + 0.2 * u), 0.15 * u[..., 0] ** 0)


def test_box_zero_set_against_true_box():
    """Rounded box: exact at face centres, inside the true box at the edges by ~rounding."""
    h = torch.tensor([[0.05, 0.03, 0.02]], dtype=F64)
    yaw = torch.tensor([0.7], dtype=F64)
    b = Box(torch.zeros(1, 3, dtype=F64), h, yaw=yaw)
    rot = torch.tensor(
        [[math.cos(0.7), -math.sin(0.7), 0], [math.sin(0.7), math.cos(0.7), 0], [0, 0, 1]],
        dtype=F64,
    )
    faces = torch.tensor([[0.05, 0, 0], [0, -0.03, 0], [0, 0, 0.02]], dtype=F64) @ rot.T
    # Off by rounding * exp(-(distance to the nearest other face) / rounding) ~ 2e-8 m here.
    sd = b.smooth_distance(faces.unsqueeze(0))
    assert bool((sd >= 0).all()) and float(sd.max()) < 0.002 * 5 * math.exp(-0.02 / 0.002)
    # The true sharp corner is outside the smooth surface, within ~2 * rounding.
    corner = (h @ rot.T).unsqueeze(0)
    sd_smooth = float(b.smooth_distance(corner))
    tau = 0.002
    assert tau * math.log(3) - 1e-9 <= sd_smooth <= tau * math.log(3) + 1e-9
    # Every point of the zero set of the potential is within 2 * rounding of the true surface.
    p, _ = b.sample_surface(2000, generator=gen(3))
    assert float(b.smooth_distance(p).max()) <= tau * math.log(3) + 1e-9
    assert float(b.smooth_distance(p).min()) >= 0


def test_cylinder_zero_set_and_rim():
    cyl = Cylinder(torch.zeros(3, dtype=F64), 0.04, 0.06)
    pts = torch.tensor([[0.04, 0, 0], [0, -0.04, 0.01], [0, 0, 0.06], [0.01, 0, -0.06]], dtype=F64)
    # Exact up to rounding * exp(-(distance to the rim) / rounding): 0.004 * exp(-0.03/0.004).
    sd = cyl.smooth_distance(pts)
    assert bool((sd >= 0).all()) and float(sd.max()) < 0.004 * math.exp(-0.029 / 0.004)
    assert float(sd[:2].max()) < 0.004 * 2 * math.exp(-0.05 / 0.004)
    # Rim is rounded by at most rounding * ln 2 per active term.
    rim = torch.tensor([[0.04, 0.0, 0.06]], dtype=F64)
    assert 0 < float(cyl.smooth_distance(rim)) <= 0.004 * math.log(2) + 1e-9
    torch.testing.assert_close(
        cyl.signed_distance(torch.tensor([[0.07, 0.0, 0.1], [0.0, 0.0, 0.0]], dtype=F64)),
        torch.tensor([0.05, -0.04], dtype=F64),
    )


def test_batched_equals_loop_and_broadcasting():
    shapes = _shapes(F64)
    for name, s in shapes.items():
        x = _queries(s, F64)
        f, g, h = s.mean_grad_hess(x)
        for b in range(2):
            kw = {
                "sphere3": lambda b, s=s: Sphere(s.center[b], s.radius[b]),
                "sphere2": lambda b, s=s: Sphere(s.center[b], s.radius[b]),
                "box3": lambda b, s=s: Box(s.center[b], s.half_extents[b], s.yaw[b]),
                "box2": lambda b, s=s: Box(s.center[b], s.half_extents[b], s.yaw[b]),
                "box4": lambda b, s=s: Box(s.center[b], s.half_extents[b]),
                "cylinder": lambda b, s=s: Cylinder(
                    s.center[b], s.radius[b], s.half_height[b], s.yaw[b]
                ),
            }[name]
            one = kw(b)
            fb, gb, hb = one.mean_grad_hess(x[b])
            torch.testing.assert_close(fb, f[b])
            torch.testing.assert_close(gb, g[b])
            torch.testing.assert_close(hb, h[b])
    # One query set shared by a batch of objects broadcasts.
    s = shapes["sphere3"]
    x = torch.zeros(5, 3, dtype=F64)
    assert s.mean(x).shape == (2, 5)


def test_bad_input():
    with pytest.raises(InputDataError, match="radius"):
        Sphere(torch.zeros(3), -1.0)
    with pytest.raises(InputDataError, match="center"):
        Sphere(torch.tensor([float("nan"), 0, 0]), 1.0)
    with pytest.raises(ShapeError, match="half_extents"):
        Box(torch.zeros(3), torch.ones(2))
    with pytest.raises(ShapeError, match="yaw"):
        Box(torch.zeros(4), torch.ones(4), yaw=0.1)
    with pytest.raises(ShapeError, match="Cylinder"):
        Cylinder(torch.zeros(2), 1.0, 1.0)
    with pytest.raises(InputDataError, match="decay"):
        Sphere(torch.zeros(3), 1.0, decay=0.0)
    s = Sphere(torch.zeros(3, dtype=F64), 1.0)
    with pytest.raises(ShapeError, match="x"):
        s.mean(torch.zeros(4, 2, dtype=F64))
    with pytest.raises(DeviceDtypeError, match="x"):
        s.mean(torch.zeros(4, 3, dtype=torch.float32))
    with pytest.raises(InputDataError, match="x"):
        s.mean(torch.full((4, 3), float("nan"), dtype=F64))


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_random_shape_derivatives_and_containment(dim):
    rs = RandomShape(3, dim, 0.3, num_features=256, generator=gen(4), dtype=F64)
    assert rs.batch_shape == (3,)
    x = torch.rand(3, 25, dim, generator=gen(5), dtype=F64) * 2 - 1
    f, g, h = rs.mean_grad_hess(x)
    fa, ga, ha = autograd_grad_hess(rs.mean, x)
    torch.testing.assert_close(f, fa, **TOL[F64])
    torch.testing.assert_close(g, ga, atol=1e-9, rtol=1e-8)
    torch.testing.assert_close(h, ha, atol=1e-8, rtol=1e-8)
    # The conditioning holds: centre at -1, boundary at the prior mean.
    torch.testing.assert_close(
        rs.mean(torch.zeros(1, dim, dtype=F64)),
        torch.full((3, 1), -1.0, dtype=F64),
        atol=1e-5,
        rtol=0,
    )
    edge = torch.full((1, dim), -1.0, dtype=F64)
    torch.testing.assert_close(rs.mean(edge), torch.ones(3, 1, dtype=F64), atol=1e-5, rtol=0)
    # A fine boundary check: no object reaches the boundary of the domain.
    ax = torch.linspace(-1, 1, 41, dtype=F64)
    grid = torch.stack(torch.meshgrid(*[ax] * dim, indexing="ij"), -1).reshape(-1, dim)
    on_b = grid[(grid.abs() == 1).any(-1)]
    assert bool((rs.mean(on_b) > 0).all())


def test_random_shape_length_scale_changes_complexity():
    """Shorter length scale -> more boundary per area (Fig. 4): count sign changes on a grid."""
    ax = torch.linspace(-1, 1, 61, dtype=F64)
    grid = torch.stack(torch.meshgrid(ax, ax, indexing="ij"), -1).reshape(-1, 2)

    def sign_changes(ls):
        rs = RandomShape(6, 2, ls, num_features=512, generator=gen(6), dtype=F64)
        neg = (rs.mean(grid) < 0).reshape(6, 61, 61)
        return float((neg[:, 1:] != neg[:, :-1]).double().sum(dim=(1, 2)).mean())

    assert sign_changes(0.1) > 2 * sign_changes(0.4)


def test_random_shape_is_a_prior_sample():
    """Away from the conditioning points the field has the prior's mean and variance."""
    rs = RandomShape(
        400,
        2,
        0.2,
        num_features=2048,
        boundary_value=None,
        max_rounds=0,
        generator=gen(7),
        dtype=F64,
        domain=(-10.0, 10.0),
    )
    x = torch.tensor([[5.0, 5.0], [5.0, 5.1]], dtype=F64)  # 25 length scales from the centre
    f = rs.mean(x)
    assert abs(float(f[:, 0].mean()) - 1.0) < 0.15
    assert abs(float(f[:, 0].var()) - 1.0) < 0.2
    # Correlation at distance 0.1 = exp(-0.1^2 / (2 * 0.04)) = 0.8825.
    corr = torch.corrcoef(f.T)[0, 1]
    assert abs(float(corr) - math.exp(-0.125)) < 0.05


def test_random_shape_warns_and_rejects_bad_input():
    # A length scale larger than the domain with a free boundary: the object must leave it.
    with pytest.warns(NumericalWarning, match=r"objects \[0, 1, 2, 3\]"):
        RandomShape(4, 2, 2.0, boundary_value=None, max_rounds=1, generator=gen(8), dtype=F64)
    with pytest.raises(InputDataError, match="length_scale"):
        RandomShape(2, 2, 0.0)
    with pytest.raises(InputDataError, match="center_value"):
        RandomShape(2, 2, 0.3, center_value=0.5)
    with pytest.raises(InputDataError, match="domain"):
        RandomShape(2, 2, 0.3, domain=(1.0, -1.0))
    rs = RandomShape(2, 2, 0.3, num_features=64, generator=gen(9), dtype=F64)
    with pytest.raises(ShapeError, match="x"):
        rs.mean(torch.zeros(3, 4, 2, dtype=F64))
