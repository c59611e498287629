"""Free space as value observations, alone and through estimate_shape / fit_shape."""

import math
from dataclasses import replace

import pytest
import torch

from tests.helpers import gen
from torch_gpis import fit_shape
from torch_gpis.errors import DeviceDtypeError, InputDataError, ShapeError
from torch_gpis.gp.estimator import FIT_SHAPE_DEFAULTS, estimate_shape
from torch_gpis.gp.free_space import (
    FREE_NOISE,
    FREE_NOISE_FLOOR,
    add_free_space,
    free_space_noise,
    free_space_values,
    nearest_distance,
)
from torch_gpis.gp.gpis import GPIS

R = 0.05  # a ball of 5 cm radius at the origin, seen from +z (an orthographic camera far above)


def _cap(n: int, seed: int = 1):
    """``n`` points and normals of the ball's upper half: what the camera sees."""
    u = torch.randn(n, 3, generator=gen(seed), dtype=torch.float64)
    u = u / u.norm(dim=-1, keepdim=True)
    u[:, 2] = u[:, 2].abs()
    return R * u, u


def _seen_free(k: int, seed: int = 2) -> torch.Tensor:
    """``k`` points the camera sees through, 0.5-4 cm off the ball: above its upper half or
    beside its outline (x^2 + y^2 > R^2), at any height."""
    q = 0.09 * (2 * torch.rand(20 * k, 3, generator=gen(seed), dtype=torch.float64) - 1)
    rad, rho = q.norm(dim=-1), q[:, :2].norm(dim=-1)
    seen = (rho > R) | (q[:, 2] > 0)
    keep = seen & (rad > R + 0.005) & (rad < R + 0.04)
    return q[keep][:k]


def test_values_noise_and_nearest_distance_against_a_loop():
    d = torch.tensor([0.0, 0.01, 0.1, math.inf], dtype=torch.float64)
    torch.testing.assert_close(free_space_values(d, 20.0), torch.tanh(20.0 * d))
    v = free_space_values(d, 20.0)
    torch.testing.assert_close(free_space_noise(v), (FREE_NOISE * v) ** 2 + FREE_NOISE_FLOOR)
    pts = torch.randn(2, 3000, 3, generator=gen(3), dtype=torch.float64)  # > one block of 2048
    sites = torch.randn(2, 7, 3, generator=gen(4), dtype=torch.float64)
    mask = torch.tensor([[True] * 7, [True, False, True, False, True, True, False]])
    got = nearest_distance(pts, sites, mask)
    for b in range(2):
        ref = [min(float((p - s).norm()) for s in sites[b][mask[b]]) for p in pts[b, -50:]]
        torch.testing.assert_close(got[b, -50:], torch.tensor(ref, dtype=got.dtype))
    assert got.shape == (2, 3000)


def test_free_points_leave_the_fit_and_equal_a_dense_condition_on_those_used():
    """Free points do not enter the fit; the posterior equals one dense condition on the surface
    and the free points it used, which are those whose value it fell short of."""
    p, n = _cap(60)
    free = _seen_free(80)
    bound = torch.full((80,), 0.02, dtype=torch.float64)
    bound[::2] = math.inf
    q = torch.randn(30, 3, generator=gen(5), dtype=torch.float64) * 0.06
    for remedy in ("none", "ellipsoid", "pseudo"):
        base = estimate_shape(p, n, remedy=remedy, steps=10)
        fit = estimate_shape(p, n, remedy=remedy, steps=10, free_points=free, free_distance=bound)
        torch.testing.assert_close(fit.length_scale, base.length_scale, rtol=0, atol=0)
        c = fit.normal_scale
        vals = torch.tanh(c * torch.minimum(torch.cdist(free, p).min(-1).values, bound))
        used = fit.free_used
        short = base.posterior.mean(free) < vals
        assert bool((used == short).all()) and 0 < int(short.sum()) < 80
        ref = base.posterior.update(free[used], None, point_noise=(0.3 * vals[used]) ** 2 + 1e-4,
                                    values=vals[used], normal_scale=c)  # fmt: skip
        torch.testing.assert_close(fit.posterior.mean(q), ref.mean(q))
        torch.testing.assert_close(fit.posterior.variance(q), ref.variance(q))
        if remedy == "none":  # against one plain dense condition on every observation
            k = int(used.sum())
            both = torch.cat([p, free[used]])
            nrm = torch.cat([n, torch.full_like(free[used], 3**-0.5)])
            noise = torch.cat([((c * fit.point_std) ** 2 + 1e-4).expand(60),
                               (0.3 * vals[used]) ** 2 + 1e-4])  # fmt: skip
            dense = GPIS(fit.posterior.kernel, 1.0).condition(
                both, nrm, point_noise=noise, normal_noise=(c * fit.normal_std) ** 2,
                normal_mask=torch.arange(60 + k) < 60, values=torch.cat([0 * p[:, 0], vals[used]]),
                normal_scale=c,
            )  # fmt: skip
            torch.testing.assert_close(fit.posterior.mean(q), dense.mean(q))
            torch.testing.assert_close(fit.posterior.variance(q), dense.variance(q))


def test_add_free_space_takes_the_points_the_mean_falls_short_of():
    p, n = _cap(60)
    free = _seen_free(120)
    post = fit_shape(p, n, steps=10)
    vals = torch.linspace(0.0, 1.0, 120, dtype=torch.float64)
    mask = torch.arange(120) % 6 != 0  # every sixth is padding
    new, used = add_free_space(post, free, vals, mask)
    short = post.mean(free) < vals
    assert bool((used == short & mask).all()) and 10 < int(used.sum()) < 100
    ref = post.update(free[used], None, point_noise=(0.3 * vals[used]) ** 2 + 1e-4,
                      values=vals[used])  # fmt: skip
    q = torch.randn(20, 3, generator=gen(8), dtype=torch.float64) * 0.06
    torch.testing.assert_close(new.mean(q), ref.mean(q))
    assert bool((new.mean(free)[used] > post.mean(free)[used]).all())  # raised where short
    # batched, each member its own count of points (padded to the larger one)
    two = fit_shape(torch.stack([p, 0.8 * p]), torch.stack([n, n]), steps=10)
    vb = torch.stack([vals, vals.flip(0)])
    nb, ub = add_free_space(two, free.expand(2, -1, -1), vb)
    for b in range(2):
        one = fit_shape((1.0, 0.8)[b] * p, n, steps=10)
        assert bool((ub[b] == (one.mean(free) < vb[b])).all())
        torch.testing.assert_close(nb.mean(q.expand(2, -1, -1))[b],
                                   add_free_space(one, free, vb[b])[0].mean(q))  # fmt: skip
    # nothing falls short: the posterior comes back as it was
    same, none = add_free_space(post, free, torch.full((120,), -1.0, dtype=torch.float64))
    assert same is post and not bool(none.any())


ROD = torch.tensor([0.05, 0.012, 0.012], dtype=torch.float64)  # an ellipsoid's half axes


def _rod_level(q: torch.Tensor) -> torch.Tensor:
    return ((q / ROD) ** 2).sum(-1)


def _rod_seen(q: torch.Tensor) -> torch.Tensor:
    """Whether a camera far above sees ``q`` `(..., 3)`: its column misses the rod, or it lies
    above the rod's top there."""
    r2 = ((q[..., :2] / ROD[:2]) ** 2).sum(-1)
    return (r2 > 1) | (q[..., 2] > ROD[2] * (1 - r2).clamp(min=0).sqrt())


def test_free_space_carves_what_a_one_sided_view_of_a_thin_rod_saw_through():
    """From the upper half of a thin rod the estimate bulges around it; the space the camera
    saw through takes most of that back, without eating into the rod."""
    u = torch.randn(400, 3, generator=gen(1), dtype=torch.float64)
    u = u / u.norm(dim=-1, keepdim=True)
    nrm = u / ROD
    up = nrm[:, 2] > 0
    p, n = (u * ROD)[up][:100], (nrm / nrm.norm(dim=-1, keepdim=True))[up][:100]
    q = 0.09 * (2 * torch.rand(12000, 3, generator=gen(2), dtype=torch.float64) - 1)
    free = q[_rod_seen(q) & (_rod_level(q) > 1.2) & (_rod_level(q) < 60)][:300]
    g = 0.065 * (2 * torch.rand(8000, 3, generator=gen(7), dtype=torch.float64) - 1)
    truth, seen = _rod_level(g) < 1, _rod_seen(g)
    # without fit_shape's bound on one-sided length scales, which alone takes this bulge back
    # (10 cells), so that the test sees what the free space does
    off = replace(FIT_SHAPE_DEFAULTS[True]["config"], one_sided_max_length_scale=None)
    est = {k: fit_shape(p, n, steps=20, config=off, **kw).mean(g) < 0 for k, kw in
           (("without", {}), ("with", {"free_points": free}))}  # fmt: skip
    bulge = {k: int((e & ~truth & seen).sum()) for k, e in est.items()}
    # measured: 481 -> 37 cells (the rod has 106), behind it 244 -> 135
    assert bulge["without"] > 2 * int(truth.sum()) and bulge["with"] < 0.2 * bulge["without"]
    behind = {k: int((e & ~truth & ~seen).sum()) for k, e in est.items()}
    assert behind["with"] < behind["without"]
    assert int((~est["with"] & truth).sum()) <= 0.02 * int(truth.sum())  # the rod stays


def test_batched_and_padded_free_points_equal_the_loop():
    p1, n1 = _cap(40, seed=1)
    p2, n2 = _cap(40, seed=3)
    f1, f2 = _seen_free(30, seed=4), _seen_free(30, seed=5)
    q = torch.randn(12, 3, generator=gen(6), dtype=torch.float64) * 0.06
    kw = {"steps": 5, "fit_points": 24}
    junk = torch.full((5, 3), float("nan"), dtype=torch.float64)
    free = torch.stack([torch.cat([f1[:25], junk]), f2])
    fmask = torch.ones(2, 30, dtype=torch.bool)
    fmask[0, 25:] = False
    got = fit_shape(torch.stack([p1, p2]), torch.stack([n1, n2]), free_points=free,
                    free_mask=fmask, **kw).mean(q.expand(2, -1, -1))  # fmt: skip
    torch.testing.assert_close(got[0], fit_shape(p1, n1, free_points=f1[:25], **kw).mean(q))
    torch.testing.assert_close(got[1], fit_shape(p2, n2, free_points=f2, **kw).mean(q))
    # one set of free points for every member broadcasts over the batch
    shared = fit_shape(torch.stack([p1, p2]), torch.stack([n1, n2]), free_points=f2, **kw)
    torch.testing.assert_close(shared.mean(q.expand(2, -1, -1))[1], got[1])


def test_bad_free_input_names_the_argument():
    p, n = _cap(20)
    free = _seen_free(10)
    with pytest.raises(ShapeError, match="free_points"):
        fit_shape(p, n, free_points=free[:, :2])
    with pytest.raises(ShapeError, match="free_points"):
        fit_shape(p, n, free_points=free[:0])
    with pytest.raises(ShapeError, match="free_points"):
        fit_shape(p, n, free_points=free.expand(3, -1, -1))
    with pytest.raises(DeviceDtypeError, match="free_points"):
        fit_shape(p, n, free_points=free.float())
    bad = free.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(InputDataError, match="free_points"):
        fit_shape(p, n, free_points=bad)
    with pytest.raises(ShapeError, match="free_mask"):
        fit_shape(p, n, free_points=free, free_mask=torch.ones(9, dtype=torch.bool))
    with pytest.raises(InputDataError, match="free_distance"):
        fit_shape(p, n, free_points=free, free_distance=torch.zeros(10, dtype=torch.float64))
    with pytest.raises(ShapeError, match="free_distance"):
        fit_shape(p, n, free_points=free, free_distance=torch.ones(4, dtype=torch.float64))
    with pytest.raises(InputDataError, match="free_points"):
        fit_shape(p, n, free_mask=torch.ones(10, dtype=torch.bool))
