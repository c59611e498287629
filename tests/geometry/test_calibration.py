"""Calibration measures: P(inside), ECE, reliability data and flagged-wrong fraction."""

from __future__ import annotations

import json
import math

import pytest
import torch

from torch_gpis import GPIS, SquaredExponential
from torch_gpis.errors import DeviceDtypeError, InputDataError, ShapeError
from torch_gpis.geometry.calibration import (
    BUCKETS,
    FIT_SHAPE_CALIBRATION,
    VIEWS,
    DistanceCalibration,
    InsideCalibration,
    calibration_key,
    expected_calibration_error,
    fit_distance_calibration,
    fit_inside_calibration,
    fit_shape_calibration,
    flagged_wrong_fraction,
    inside_probability,
    load_calibration_maps,
    observation_distance,
    posterior_inside_probability,
    reliability,
)


def phi(z: float) -> float:
    return 0.5 * math.erfc(-z / math.sqrt(2.0))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_inside_probability_values(dtype):
    mean = torch.tensor([-1.0, 0.0, 1.0, -2.0, 0.0, 3.0, 10.0], dtype=dtype)
    var = torch.tensor([1.0, 4.0, 1.0, 0.0, 0.0, 0.0, 1.0], dtype=dtype)
    p = inside_probability(mean, var)
    assert p.dtype == dtype
    want = [phi(1.0), 0.5, phi(-1.0), 1.0, 0.0, 0.0, phi(-10.0)]
    tol = 1e-12 if dtype == torch.float64 else 1e-6
    torch.testing.assert_close(p, torch.tensor(want, dtype=dtype), atol=tol, rtol=1e-5)
    # the far tail is resolved, not rounded to 0 (erfc, not 1 - Phi)
    assert float(p[-1]) > 0
    # a scalar variance broadcasts
    torch.testing.assert_close(
        inside_probability(mean[:3], torch.tensor(1.0, dtype=dtype)),
        torch.tensor([phi(1.0), 0.5, phi(-1.0)], dtype=dtype),
    )


def _hand_case():
    """450 cells (+ 100 saturated) with known confidences and inside counts."""
    groups = [  # (P, cells, inside)
        (0.55, 100, 33),
        (0.85, 300, 180),
        (0.01, 50, 5),  # saturated, 5 wrong
        (0.99, 50, 40),  # saturated, 10 wrong
        (0.15, 50, 15),  # 0.15 -> bin 1, true 0.30
    ]
    prob, truth = [], []
    for p, n, k in groups:
        prob += [p] * n
        truth += [True] * k + [False] * (n - k)
    return torch.tensor(prob, dtype=torch.float64), torch.tensor(truth)


def test_hand_computed_ece_reliability_and_flagged():
    prob, truth = _hand_case()
    ece = expected_calibration_error(prob, truth)
    want = (100 * 0.22 + 300 * 0.25 + 50 * 0.15) / 450
    assert float(ece) == pytest.approx(want, abs=1e-12)
    r = reliability(prob, truth)
    assert r.count.tolist() == [0, 50, 0, 0, 0, 100, 0, 0, 300, 0]
    torch.testing.assert_close(r.confidence[[1, 5, 8]], torch.tensor([0.15, 0.55, 0.85]).double())
    torch.testing.assert_close(r.frequency[[1, 5, 8]], torch.tensor([0.30, 0.33, 0.60]).double())
    assert r.confidence[0] == 0 and r.frequency[0] == 0  # empty bins report 0
    torch.testing.assert_close(r.edges, torch.linspace(0, 1, 11, dtype=torch.float64))
    # wrong: 67 (at .55) + 120 (at .85) + 15 (at .15, predicted outside) flagged; 5 + 10 not
    flagged = flagged_wrong_fraction(prob, truth)
    assert float(flagged) == pytest.approx((67 + 120 + 15) / (67 + 120 + 15 + 15), abs=1e-12)
    # bins and saturation levels are configurable: with 2 bins .55 and .85 share [0.5, 1]
    ece2 = expected_calibration_error(prob, truth, bins=2, low=0.1, high=0.9)
    conf = (100 * 0.55 + 300 * 0.85) / 400
    freq = (33 + 180) / 400
    assert float(ece2) == pytest.approx((400 * abs(conf - freq) + 50 * 0.15) / 450, abs=1e-12)
    # all of [0, 1]: the saturated cells enter too
    r_all = reliability(prob, truth, low=0.0, high=1.0)
    assert r_all.count[0] == 50 and r_all.count[9] == 50
    assert float(flagged_wrong_fraction(prob, truth, low=0.0, high=1.0)) == 1.0


def test_saturation_levels_are_inclusive_and_one_lands_in_the_last_bin():
    prob = torch.tensor([0.02, 0.98, 0.0199, 0.9801, 1.0, 0.0], dtype=torch.float64)
    truth = torch.tensor([False, True, False, True, True, False])
    r = reliability(prob, truth)
    assert r.count.sum() == 2 and r.count[0] == 1 and r.count[9] == 1
    r = reliability(prob, truth, low=0.0, high=1.0)
    assert r.count[9] == 3 and r.count[0] == 3


def test_monte_carlo_calibrated_and_overconfident():
    gen = torch.Generator().manual_seed(0)
    n = 200_000
    p = torch.rand(n, generator=gen, dtype=torch.float64)
    truth = torch.rand(n, generator=gen, dtype=torch.float64) < p  # inside with probability p
    # calibrated: the per-bin frequency deviates by ~ sqrt(p (1 - p) / 19600) <= 0.0036
    assert float(expected_calibration_error(p, truth)) < 0.01
    r = reliability(p, truth)
    assert float((r.frequency - r.confidence).abs().max()) < 0.015
    # overconfident: it says 0.75 where the truth is inside 60 % of the time: ECE 0.15
    q = torch.full((n,), 0.75, dtype=torch.float64)
    t60 = torch.rand(n, generator=gen, dtype=torch.float64) < 0.6
    assert float(expected_calibration_error(q, t60)) == pytest.approx(0.15, abs=0.005)


def test_gp_posterior_is_calibrated_on_functions_drawn_from_its_prior():
    """When the shape is a draw from the GP's own prior, P(inside) means what it says."""
    gen = torch.Generator().manual_seed(1)
    b, ls, s2, m0 = 1500, 0.2, 1.0, 0.3
    xo = torch.tensor([[0.1], [0.45], [0.8]], dtype=torch.float64)  # observed
    xq = torch.linspace(0.0, 1.0, 21, dtype=torch.float64).unsqueeze(-1)  # queried
    x = torch.cat([xo, xq])
    k = s2 * torch.exp(-torch.cdist(x, x).square() / (2 * ls**2))
    chol = torch.linalg.cholesky(k + 1e-9 * torch.eye(len(x), dtype=torch.float64))
    f = m0 + (chol @ torch.randn(len(x), b, generator=gen, dtype=torch.float64)).T  # (B, 24)
    gp = GPIS(SquaredExponential(length_scale=ls, variance=s2), prior_mean=m0)
    post = gp.condition(xo.expand(b, 3, 1), values=f[:, :3], point_noise=1e-8)
    prob = posterior_inside_probability(post, xq)  # (B, 21)
    truth = f[:, 3:] < 0
    pooled = prob.reshape(-1), truth.reshape(-1)
    ece = float(expected_calibration_error(*pooled))
    assert ece < 0.03
    # the expected share of flagged mistakes follows from P itself: P(wrong) = min(P, 1 - P)
    p = pooled[0]
    risk = torch.minimum(p, 1 - p)
    ns = (p >= 0.02) & (p <= 0.98)
    want = float(risk[ns].sum() / risk.sum())
    assert float(flagged_wrong_fraction(*pooled)) == pytest.approx(want, abs=0.01)
    # a posterior whose std is halved (overconfident) or doubled (underconfident) fails
    m, v = post.mean_and_variance(xq)
    for scale in (0.25, 4.0):
        wrong_std = inside_probability(m, v * scale).reshape(-1)
        assert float(expected_calibration_error(wrong_std, pooled[1])) > 0.05


def test_batched_with_mask_matches_per_object():
    gen = torch.Generator().manual_seed(2)
    prob = torch.rand(2, 3, 500, generator=gen, dtype=torch.float64)
    truth = torch.rand(2, 3, 500, generator=gen) < 0.4
    mask = torch.rand(2, 3, 500, generator=gen) < 0.7
    ece = expected_calibration_error(prob, truth, mask)
    flag = flagged_wrong_fraction(prob, truth, mask)
    r = reliability(prob, truth, mask)
    assert ece.shape == (2, 3) and flag.shape == (2, 3) and r.count.shape == (2, 3, 10)
    for i in range(2):
        for j in range(3):
            sel = mask[i, j]
            p, t = prob[i, j][sel], truth[i, j][sel]
            torch.testing.assert_close(ece[i, j], expected_calibration_error(p, t))
            torch.testing.assert_close(flag[i, j], flagged_wrong_fraction(p, t))
            torch.testing.assert_close(r.count[i, j], reliability(p, t).count)
    # a truth shared by the batch broadcasts
    e2 = expected_calibration_error(prob, truth[0, 0])
    torch.testing.assert_close(e2[1, 2], expected_calibration_error(prob[1, 2], truth[0, 0]))


def test_degenerate_objects():
    # nothing wrong: every mistake (of none) is flagged; nothing non-saturated: ECE 0
    prob = torch.tensor([[0.0, 1.0, 0.99], [0.5, 0.6, 0.01]], dtype=torch.float32)
    truth = torch.tensor([[False, True, True], [True, True, False]])
    assert flagged_wrong_fraction(prob, truth).tolist() == [1.0, 1.0]
    ece = expected_calibration_error(prob, truth)
    assert ece.dtype == torch.float32 and float(ece[0]) == 0.0
    assert float(ece[1]) == pytest.approx(0.45, abs=1e-6)  # bin 5: conf .55, freq 1


def test_posterior_inside_probability_chunks_and_matches_moments():
    gp = GPIS(SquaredExponential(length_scale=0.3), prior_mean=1.0)
    pts = torch.tensor([[0.5, 0.0], [-0.5, 0.0], [0.0, 0.5], [0.0, -0.5]], dtype=torch.float64)
    post = gp.condition(pts, pts / 0.5, point_noise=1e-4, normal_noise=1e-2, normal_scale=3.0)
    q = torch.rand(37, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    p = posterior_inside_probability(post, q, chunk=5)
    m, v = post.mean_and_variance(q)
    torch.testing.assert_close(p, inside_probability(m, v))
    torch.testing.assert_close(posterior_inside_probability(post, q), p)


def test_bad_input():
    p = torch.tensor([0.2, 0.7], dtype=torch.float64)
    t = torch.tensor([False, True])
    with pytest.raises(InputDataError, match="`prob`"):
        expected_calibration_error(torch.tensor([0.2, 1.5], dtype=torch.float64), t)
    with pytest.raises(InputDataError, match="`prob`"):
        reliability(torch.tensor([0.2, math.nan], dtype=torch.float64), t)
    with pytest.raises(TypeError, match="`prob`"):
        flagged_wrong_fraction(torch.tensor([0, 1]), t)
    with pytest.raises(TypeError, match="`truth`"):
        expected_calibration_error(p, torch.tensor([0.0, 1.0]))
    with pytest.raises(TypeError, match="`mask`"):
        expected_calibration_error(p, t, torch.tensor([1, 0]))
    with pytest.raises(ShapeError, match="`truth`"):
        reliability(p, torch.tensor([False, True, True]))
    with pytest.raises(ShapeError, match="`mask`"):
        flagged_wrong_fraction(p, t, torch.tensor([True, False, True]))
    with pytest.raises(ShapeError, match="`prob`"):
        reliability(torch.tensor(0.5, dtype=torch.float64), torch.tensor(True))
    with pytest.raises(InputDataError, match="`bins`"):
        expected_calibration_error(p, t, bins=0)
    with pytest.raises(InputDataError, match="`low`"):
        reliability(p, t, low=0.6, high=0.4)
    with pytest.raises(InputDataError, match="`high`"):
        flagged_wrong_fraction(p, t, high=1.2)
    with pytest.raises(InputDataError, match="`variance`"):
        inside_probability(p, torch.tensor([1.0, -1.0], dtype=torch.float64))
    with pytest.raises(InputDataError, match="`mean`"):
        inside_probability(torch.tensor([math.inf, 0.0], dtype=torch.float64), p)
    with pytest.raises(TypeError, match="`variance`"):
        inside_probability(p, torch.tensor([1, 2]))
    with pytest.raises(ShapeError, match="`variance`"):
        inside_probability(p, torch.ones(3, dtype=torch.float64))
    with pytest.raises(TypeError, match="`posterior`"):
        posterior_inside_probability(lambda x: x.sum(-1), torch.zeros(3, 2))
    if torch.cuda.is_available():
        with pytest.raises(DeviceDtypeError, match="`truth`"):
            reliability(p.cuda(), t)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_device_follows_inputs():
    prob, truth = _hand_case()
    ece = expected_calibration_error(prob.cuda(), truth.cuda())
    assert ece.is_cuda
    assert float(ece) == pytest.approx(float(expected_calibration_error(prob, truth)), abs=1e-12)


def test_inside_calibration_map_values_and_identity():
    mean = torch.tensor([-0.2, 0.0, 0.3, 1.0, -3.0], dtype=torch.float64)
    var = torch.tensor([0.04, 0.01, 0.01, 0.25, 0.01], dtype=torch.float64)
    raw = inside_probability(mean, var)
    torch.testing.assert_close(InsideCalibration()(mean, var), raw)
    cal = InsideCalibration(knots=(0.3, 0.6), values=(0.1, 0.9))
    p = torch.tensor([0.0, 0.01, 0.02, 0.16, 0.3, 0.45, 0.6, 0.79, 0.98, 0.99, 1.0])
    want = [0.0, 0.01, 0.02, 0.06, 0.1, 0.5, 0.9, 0.94, 0.98, 0.99, 1.0]
    torch.testing.assert_close(cal.map(p.double()), torch.tensor(want, dtype=torch.float64))
    torch.testing.assert_close(cal(mean, var), cal.map(raw))
    for bad in (
        {"knots": (0.3,), "values": ()},
        {"knots": (0.5, 0.4), "values": (0.3, 0.4)},
        {"knots": (0.01,), "values": (0.3,)},
        {"knots": (0.3, 0.5), "values": (0.4, 0.3)},
        {"knots": (0.3,), "values": (0.99,)},
    ):
        with pytest.raises(InputDataError):
            InsideCalibration(**bad)


def test_fit_inside_calibration_is_monotone_and_calibrates_held_out_cells():
    """Posteriors whose P is too timid, P = Phi(z / 2) where Phi(z) is the truth's chance:
    the isotonic fit on one set of cells calibrates another (ECE well below the raw one) and
    keeps the saturated cells and the flagged-wrong fraction as they were."""

    def cells(seed):
        g = torch.Generator().manual_seed(seed)
        z = 3.0 * torch.randn(4, 20000, generator=g, dtype=torch.float64)
        truth = torch.rand(4, 20000, generator=g, dtype=torch.float64) < 0.5 * torch.erfc(
            -z / math.sqrt(2.0)
        )
        return 0.5 * torch.erfc(-(z / 2.0) / math.sqrt(2.0)), truth

    p_fit, t_fit = cells(0)
    cal = fit_inside_calibration(p_fit, t_fit)
    assert len(cal.knots) >= 10
    assert all(b >= a for a, b in zip(cal.values, cal.values[1:], strict=False))
    p, t = cells(1)
    q = cal.map(p)
    assert float(expected_calibration_error(q, t).max()) < 0.02
    assert float(expected_calibration_error(p, t).min()) > 0.05
    sat = (p < 0.02) | (p > 0.98)
    torch.testing.assert_close(q[sat], p[sat], rtol=1e-12, atol=1e-15)
    assert bool(((q >= 0.02) & (q <= 0.98))[~sat].all())


def test_fit_shape_calibration_keys_and_maps():
    """Every view and bucket has a valid monotone map fixed at low and high; the lookup takes
    the densest bucket whose fewest points the count reaches; one-sided fits without normals
    get the points-only maps."""
    assert set(FIT_SHAPE_CALIBRATION) == {(v, b) for v in VIEWS for b in BUCKETS}
    p = torch.linspace(0, 1, 101, dtype=torch.float64)
    for (view, fewest), cal in FIT_SHAPE_CALIBRATION.items():
        normals, one_sided = view != "points", view == "one-sided"
        assert fit_shape_calibration(normals, fewest, one_sided) is cal
        doubted = (p >= cal.low) & (p <= cal.high)
        if isinstance(cal, DistanceCalibration):
            for d in (0.0, 0.12, 0.5, 3.0):  # monotone in P in every band, doubted stays doubted
                q = cal.map(p, torch.full_like(p, d))
                assert bool((q[1:] >= q[:-1]).all())
                assert bool(((q >= cal.low) & (q <= cal.high))[doubted].all())
            continue
        q = cal.map(p)
        assert bool((q[1:] >= q[:-1]).all())
        torch.testing.assert_close(q[~doubted], p[~doubted])
    assert calibration_key(True, 400) == ("normals", 283)
    assert calibration_key(True, 282, one_sided=True) == ("one-sided", 141)
    assert calibration_key(False, 25) == ("points", 0)
    assert calibration_key(False, 50, one_sided=True) == ("points", 35)
    assert calibration_key(True, 70) == ("normals", 35)
    for bad in (-1, 2.5, True):
        with pytest.raises(InputDataError, match="points"):
            fit_shape_calibration(True, bad)


def test_observation_distance_against_brute_force_mask_and_scale():
    g = torch.Generator().manual_seed(3)
    pts = torch.randn(2, 7, 3, generator=g, dtype=torch.float64)
    query = torch.randn(11, 3, generator=g, dtype=torch.float64)
    mask = torch.ones(2, 7, dtype=torch.bool)
    mask[1, 5:] = False
    d = observation_distance(pts, query, mask, chunk=4)
    assert d.shape == (2, 11) and d.dtype == torch.float64
    for b in range(2):
        real = pts[b][mask[b]]
        rms = (real - real.mean(0)).square().sum(-1).mean().sqrt()
        want = torch.cdist(query, real).min(-1).values / rms
        torch.testing.assert_close(d[b], want)
    # in RMS radii: the same for the object 10 times larger; per-member queries work too
    torch.testing.assert_close(observation_distance(10 * pts, 10 * query, mask), d)
    torch.testing.assert_close(observation_distance(pts, query.expand(2, 11, 3), mask), d)
    with pytest.raises(ShapeError, match="query"):
        observation_distance(pts, query[:, :2])
    with pytest.raises(InputDataError, match="2 real points"):
        observation_distance(pts, query, torch.zeros(2, 7, dtype=torch.bool))
    with pytest.raises(TypeError, match="mask"):
        observation_distance(pts, query, torch.ones(2, 7))
    with pytest.raises(InputDataError, match="coincide"):
        observation_distance(torch.zeros(1, 3, 3, dtype=torch.float64), query)


def test_distance_calibration_map_values_bands_and_doubt():
    cal = DistanceCalibration(
        edges=(0.0, 0.5),
        knots=((0.3, 0.6), (0.01, 0.5, 0.999)),
        values=((0.1, 0.9), (0.0, 0.4, 0.8)),
    )
    p = torch.tensor([0.0, 0.3, 0.45, 0.99, 0.0, 0.005, 0.25, 0.5, 0.99, 1.0], dtype=torch.float64)
    d = torch.tensor([0.1, 0.2, 0.49, 0.0, 0.5, 0.7, 2.0, 0.5, 9.0, 0.6], dtype=torch.float64)
    # band 0: 0.1 below 0.3 (a doubted cell stays >= low); band 1: linear between its knots
    want = [0.1, 0.1, 0.5, 0.9, 0.0, 0.0, 0.4 * 0.24 / 0.49, 0.4, 0.4 + 0.4 * 0.49 / 0.499, 0.8]
    torch.testing.assert_close(cal.map(p, d), torch.tensor(want, dtype=torch.float64))
    mean = torch.tensor([-1.0, 0.5], dtype=torch.float64)
    var = torch.tensor([0.25, 1.0], dtype=torch.float64)
    dist = torch.tensor([0.7, 0.1], dtype=torch.float64)
    torch.testing.assert_close(cal(mean, var, dist), cal.map(inside_probability(mean, var), dist))
    # a band that maps everything to 0: a doubted cell stays at low, a sure-inside one becomes
    # doubted (low), never sure of the outside
    low = DistanceCalibration((0.0,), ((0.5,),), ((0.0,),))
    torch.testing.assert_close(
        low.map(torch.tensor([0.3, 0.01, 0.99]).double(), torch.zeros(3).double()),
        torch.tensor([0.02, 0.0, 0.02]).double(),
    )
    high = DistanceCalibration((0.0,), ((0.5,),), ((1.0,),))
    torch.testing.assert_close(
        high.map(torch.tensor([0.3, 0.01, 0.99]).double(), torch.zeros(3).double()),
        torch.tensor([0.98, 0.98, 1.0]).double(),
    )
    with pytest.raises(InputDataError, match="distance"):
        cal.map(p, -d)
    for bad in (
        {"edges": (0.1,), "knots": ((0.5,),), "values": ((0.5,),)},
        {"edges": (0.0, 0.0), "knots": ((0.5,),) * 2, "values": ((0.5,),) * 2},
        {"edges": (0.0,), "knots": ((0.5,),) * 2, "values": ((0.5,),)},
        {"edges": (0.0,), "knots": ((),), "values": ((),)},
        {"edges": (0.0,), "knots": ((0.5, 0.4),), "values": ((0.1, 0.2),)},
        {"edges": (0.0,), "knots": ((0.4, 0.5),), "values": ((0.3, 0.2),)},
        {"edges": (0.0,), "knots": ((1.5,),), "values": ((0.3,),)},
    ):
        with pytest.raises(InputDataError):
            DistanceCalibration(**bad)


def _far_wrong_cells(seed: int, n: int = 40000):
    """Near cells (distance < 0.2) calibrated; far ones (0.4-1) saturated at P = 1 or 0 but
    inside only 80 % / 10 % of the time: the saturated mistakes a P-only map cannot doubt."""
    g = torch.Generator().manual_seed(seed)
    dist = torch.where(
        torch.rand(n, generator=g, dtype=torch.float64) < 0.5,
        0.2 * torch.rand(n, generator=g, dtype=torch.float64),
        0.4 + 0.6 * torch.rand(n, generator=g, dtype=torch.float64),
    )
    far = dist >= 0.4
    u = torch.rand(n, generator=g, dtype=torch.float64)
    side = torch.rand(n, generator=g, dtype=torch.float64) < 0.5
    p = torch.where(far, side.double(), u)
    chance = torch.where(far, torch.where(side, 0.8, 0.1).double(), u)
    truth = torch.rand(n, generator=g, dtype=torch.float64) < chance
    return p, dist, truth


def test_fit_distance_calibration_doubts_sure_far_mistakes_on_held_out_cells():
    p, dist, truth = _far_wrong_cells(0)
    cal = fit_distance_calibration(p, dist, truth, edges=(0.0, 0.2, 0.4))
    assert cal.edges == (0.0, 0.2, 0.4)
    # the empty middle band takes the first band's map
    assert cal.knots[1] == cal.knots[0] and cal.values[1] == cal.values[0]
    p2, d2, t2 = _far_wrong_cells(1)
    q = cal.map(p2, d2)
    far = d2 >= 0.4
    torch.testing.assert_close(
        q[far & (p2 == 1)], torch.full_like(q[far & (p2 == 1)], 0.8), atol=0.01, rtol=0
    )
    torch.testing.assert_close(
        q[far & (p2 == 0)], torch.full_like(q[far & (p2 == 0)], 0.1), atol=0.01, rtol=0
    )
    # the P-only map keeps the far mistakes saturated; this one flags them and stays calibrated
    far_wrong = far & ((p2 > 0.5) != t2)
    assert int(far_wrong.sum()) > 1000
    assert float(flagged_wrong_fraction(p2, t2, far)) == 0.0
    assert float(flagged_wrong_fraction(q, t2, far)) == 1.0
    assert float(flagged_wrong_fraction(q, t2)) > float(flagged_wrong_fraction(p2, t2)) + 0.2
    assert float(expected_calibration_error(q, t2)) < 0.02
    assert float(expected_calibration_error(fit_inside_calibration(p, truth).map(p2), t2)) < 0.02
    # doubted cells stay doubted; the near band is close to the identity (it was calibrated)
    doubted = (p2 >= 0.02) & (p2 <= 0.98)
    assert bool(((q >= 0.02) & (q <= 0.98))[doubted].all())
    assert float((q - p2)[~far & doubted].abs().max()) < 0.06


def test_load_calibration_maps_reads_both_kinds():
    text = json.dumps(
        {
            "calibration": {
                "normals/0": {"knots": [0.3], "values": [0.2], "low": 0.02, "high": 0.98},
                "one-sided/35": {
                    "edges": [0.0, 0.5],
                    "knots": [[0.5], [0.2, 0.9]],
                    "values": [[0.5], [0.1, 0.7]],
                    "low": 0.02,
                    "high": 0.98,
                },
            }
        }
    )
    maps = load_calibration_maps(text)
    assert maps[("normals", 0)] == InsideCalibration((0.3,), (0.2,))
    assert maps[("one-sided", 35)] == DistanceCalibration(
        (0.0, 0.5), ((0.5,), (0.2, 0.9)), ((0.5,), (0.1, 0.7))
    )
