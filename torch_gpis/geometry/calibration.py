"""Is the posterior's uncertainty calibrated? P(inside) on a grid, ECE, reliability, flagged errors.

A GP posterior gives each grid cell a Gaussian ``f(x) ~ N(mean, var)``, hence the probability
``P(inside) = P(f < 0) = Phi(-mean / std)`` (:func:`inside_probability`). Compared with the true
inside mask of the object (:func:`~torch_gpis.geometry.grid.inside` of a mesh or shape):

* :func:`reliability` bins the cells by their ``P`` and reports per bin the mean ``P``
  (confidence), the fraction truly inside (frequency) and the number of cells: the data of a
  reliability diagram. Calibrated means frequency = confidence in every bin.
* :func:`expected_calibration_error` is the count-weighted mean of ``|frequency - confidence|``
  over the bins.
* :func:`flagged_wrong_fraction`: of the cells the estimate classifies wrongly (predicted inside
  iff ``P > 1/2``, i.e. ``mean < 0``, the convention of the similarity), the fraction whose ``P``
  admits doubt at all.

A posterior's variance is that of its model; where the model is wrong (a length scale that
cannot follow the detail, a prior mean that is too fat) its ``P`` is off in a way that repeats
from shape to shape (docs/experiments.md). :class:`InsideCalibration` is a monotone map of the
posterior's ``P`` to a calibrated one that keeps ``low`` and ``high`` fixed, so it changes
neither the saturated cells nor the flagged-wrong fraction; :func:`fit_inside_calibration` fits
it by isotonic regression on shapes with known insides. Report it on other shapes. A map of
``P`` alone cannot doubt a cell the posterior is sure of; :class:`DistanceCalibration` adds a
second feature, the cell's distance to the nearest observed point
(:func:`observation_distance`), and maps ``P`` per distance band, saturated cells included
(:func:`fit_distance_calibration`): behind the visible half of a one-sided view the posterior
is sure of volume that is not there, and those cells are far from every observation.

Only *non-saturated* cells, ``low <= P <= high`` (default 0.02 and 0.98), enter the ECE and the
reliability data: far from the surface nearly every cell has ``P`` at 0 or 1 and is right, which
would hide any miscalibration near the surface. Saturated cells that are wrong are what
:func:`flagged_wrong_fraction` counts. Bins split ``[0, 1]`` evenly (10 bins: ``[0, 0.1)``, ...,
``[0.9, 1]``); a cell's bin is ``floor(P * bins)``.

All functions are batched over objects: ``prob`` and ``truth`` `(..., G)` broadcast together, an
optional bool ``mask`` `(..., G)` selects the cells that count (e.g. a region of interest), and
the results are `(...)` (or `(..., bins)`) on the inputs' device in ``prob``'s dtype.
Measurements on pybullet_data meshes: docs/experiments.md.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from importlib import resources

import torch

from torch_gpis._validation import broadcast_shapes, check_floating, check_min_dim
from torch_gpis.errors import DeviceDtypeError, InputDataError, ShapeError
from torch_gpis.geometry.grid import CHUNK

__all__ = [
    "BUCKETS",
    "DistanceCalibration",
    "FIT_SHAPE_CALIBRATION",
    "VIEWS",
    "calibration_key",
    "InsideCalibration",
    "Reliability",
    "expected_calibration_error",
    "fit_distance_calibration",
    "fit_inside_calibration",
    "fit_shape_calibration",
    "flagged_wrong_fraction",
    "inside_probability",
    "observation_distance",
    "posterior_inside_probability",
    "reliability",
]


def inside_probability(mean: torch.Tensor, variance: torch.Tensor) -> torch.Tensor:
    """``P(f < 0) = Phi(-mean / std)`` for Gaussian ``f`` with ``mean`` and ``variance`` `(..., G)`.

    Where the variance is 0 the probability is 1 for ``mean < 0`` and 0 otherwise (the limit of
    the Gaussian, with ``f = 0`` counted outside as in :func:`~torch_gpis.geometry.grid.inside`).

    Args:
        mean: Posterior mean `(..., G)`.
        variance: Posterior variance `(..., G)` (broadcasts with ``mean``), finite and >= 0.

    Returns:
        `(..., G)` probabilities in ``[0, 1]``, ``mean``'s dtype and device.
    """
    check_floating("mean", mean)
    check_floating("variance", variance)
    _same_place("variance", variance, "mean", mean)
    _shape("variance", variance, mean.shape)
    if not bool(torch.isfinite(mean).all()):
        raise InputDataError("`mean` holds NaN or inf")
    if not bool(torch.isfinite(variance).all()) or bool((variance < 0).any()):
        raise InputDataError("`variance` must be finite and >= 0 everywhere")
    std = variance.sqrt()
    pos = std > 0
    z = -mean / torch.where(pos, std, torch.ones_like(std))
    p = 0.5 * torch.erfc(-z / math.sqrt(2.0))  # Phi(z) without the cancellation of 1 - Phi(-z)
    return torch.where(pos, p, (mean < 0).to(p.dtype))


def posterior_inside_probability(posterior, points: torch.Tensor, chunk: int = CHUNK):
    """:func:`inside_probability` of a posterior (anything with ``mean_and_variance``) on points.

    Args:
        posterior: E.g. a :class:`~torch_gpis.gp.Posterior` with batch shape ``(...)``.
        points: Query points `(G, d)` (shared) or `(..., G, d)`.
        chunk: Points per posterior call (bounds the memory of the cross-covariances).

    Returns:
        `(..., G)` probabilities.
    """
    if not callable(getattr(posterior, "mean_and_variance", None)):
        raise TypeError(
            f"`posterior` must have a mean_and_variance method, got {type(posterior)!r}"
        )
    check_floating("points", points)
    check_min_dim("points", points, 2, "(..., G, d)")
    if not isinstance(chunk, int) or chunk < 1:
        raise InputDataError(f"`chunk` must be a positive int, got {chunk!r}")
    out = []
    for i in range(0, points.shape[-2], chunk):
        m, v = posterior.mean_and_variance(points[..., i : i + chunk, :])
        out.append(inside_probability(m, v))
    return torch.cat(out, -1)


@dataclass
class Reliability:
    """Reliability-diagram data per object and bin, each `(..., bins)`.

    Attributes:
        confidence: Mean ``P(inside)`` of the non-saturated cells in the bin (0 where empty).
        frequency: Fraction of them truly inside (0 where empty).
        count: Number of them (integer-valued, ``prob``'s dtype).
        edges: Bin edges `(bins + 1,)` over ``[0, 1]``.
    """

    confidence: torch.Tensor
    frequency: torch.Tensor
    count: torch.Tensor
    edges: torch.Tensor


def reliability(
    prob: torch.Tensor,
    truth: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    bins: int = 10,
    low: float = 0.02,
    high: float = 0.98,
) -> Reliability:
    """Per-bin confidence, frequency and count of the cells with ``low <= prob <= high``.

    Args:
        prob: ``P(inside)`` `(..., G)` in ``[0, 1]``.
        truth: Bool `(..., G)`, True where the object truly is (broadcasts with ``prob``).
        mask: Optional bool `(..., G)`: only True cells count.
        bins: Number of equal bins over ``[0, 1]``.
        low: Smallest non-saturated ``P``.
        high: Largest non-saturated ``P``.

    Returns:
        A :class:`Reliability`; sum the counts over ``...`` and the weighted sums for a
        diagram of several objects together.
    """
    p, t, m = _inputs(prob, truth, mask)
    _bins_range(bins, low, high)
    keep = m & (p >= low) & (p <= high)
    idx = (p * bins).floor().long().clamp(0, bins - 1)
    w = keep.to(p.dtype)
    zeros = torch.zeros(p.shape[:-1] + (bins,), dtype=p.dtype, device=p.device)
    count = zeros.scatter_add(-1, idx, w)
    conf = zeros.scatter_add(-1, idx, w * p)
    freq = zeros.scatter_add(-1, idx, w * t.to(p.dtype))
    some = count > 0
    safe = torch.where(some, count, torch.ones_like(count))
    edges = torch.linspace(0.0, 1.0, bins + 1, dtype=p.dtype, device=p.device)
    return Reliability(
        confidence=torch.where(some, conf / safe, zeros),
        frequency=torch.where(some, freq / safe, zeros),
        count=count,
        edges=edges,
    )


def expected_calibration_error(
    prob: torch.Tensor,
    truth: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    bins: int = 10,
    low: float = 0.02,
    high: float = 0.98,
) -> torch.Tensor:
    """ECE ``sum_b (n_b / n) |frequency_b - confidence_b|`` over the non-saturated cells `(...)`.

    Arguments as :func:`reliability`. An object without any non-saturated cell gets 0 (no cell
    whose probability could be miscalibrated; its saturated mistakes show in
    :func:`flagged_wrong_fraction`); check ``reliability(...).count`` when that matters.

    Returns:
        `(...)` errors in ``[0, 1]``.
    """
    r = reliability(prob, truth, mask, bins=bins, low=low, high=high)
    n = r.count.sum(-1)
    gap = (r.count * (r.frequency - r.confidence).abs()).sum(-1)
    return torch.where(n > 0, gap / torch.where(n > 0, n, torch.ones_like(n)), torch.zeros_like(n))


def flagged_wrong_fraction(
    prob: torch.Tensor,
    truth: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    low: float = 0.02,
    high: float = 0.98,
) -> torch.Tensor:
    """Of the wrongly classified cells, the fraction with ``low <= prob <= high`` `(...)`.

    A cell is predicted inside iff ``prob > 1/2`` (``mean < 0``) and wrong where that differs
    from ``truth``. An object with no wrong cell gets 1 (every mistake, of none, was flagged).

    Args:
        prob: ``P(inside)`` `(..., G)` in ``[0, 1]``.
        truth: Bool `(..., G)` true inside mask.
        mask: Optional bool `(..., G)`: only True cells count.
        low: Smallest ``P`` that counts as uncertain.
        high: Largest ``P`` that counts as uncertain.

    Returns:
        `(...)` fractions in ``[0, 1]``, ``prob``'s dtype.
    """
    p, t, m = _inputs(prob, truth, mask)
    _bins_range(1, low, high)
    wrong = m & ((p > 0.5) != t)
    flagged = wrong & (p >= low) & (p <= high)
    n = wrong.sum(-1).to(p.dtype)
    f = flagged.sum(-1).to(p.dtype)
    return torch.where(n > 0, f / torch.where(n > 0, n, torch.ones_like(n)), torch.ones_like(n))


# ------------------------------------------------------------------------------------------------
# checks


def _same_place(name: str, t: torch.Tensor, ref_name: str, ref: torch.Tensor) -> None:
    if t.device != ref.device:
        raise DeviceDtypeError(f"`{name}` is on {t.device} but `{ref_name}` is on {ref.device}")


def _shape(name: str, t: torch.Tensor, ref) -> torch.Size:
    """The broadcast of ``t.shape`` and the shape ``ref``; the error names ``name``."""
    try:
        return broadcast_shapes(t.shape, ref)
    except ShapeError as exc:
        raise ShapeError(
            f"`{name}` of shape {tuple(t.shape)} does not broadcast with {tuple(ref)}"
        ) from exc


def _inputs(prob, truth, mask):
    """``prob``, ``truth`` and ``mask`` broadcast to one `(..., G)` shape, checked."""
    check_floating("prob", prob)
    check_min_dim("prob", prob, 1, "(..., G)")
    if not bool(torch.isfinite(prob).all()) or bool(((prob < 0) | (prob > 1)).any()):
        raise InputDataError("`prob` must hold probabilities in [0, 1] (no NaN)")
    tensors = {"truth": truth} if mask is None else {"truth": truth, "mask": mask}
    for name, t in tensors.items():
        if not isinstance(t, torch.Tensor) or t.dtype != torch.bool:
            raise TypeError(f"`{name}` must be a bool tensor of shape (..., G), got {_desc(t)}")
        _same_place(name, t, "prob", prob)
    shape = prob.shape
    for name, t in tensors.items():
        shape = _shape(name, t, shape)
    p = prob.expand(shape)
    t = truth.expand(shape)
    m = torch.ones((), dtype=torch.bool, device=prob.device) if mask is None else mask
    return p, t, m.expand(shape)


def _desc(t) -> str:
    return f"dtype {t.dtype}" if isinstance(t, torch.Tensor) else repr(type(t))


def _bins_range(bins, low, high) -> None:
    if isinstance(bins, bool) or not isinstance(bins, int) or bins < 1:
        raise InputDataError(f"`bins` must be a positive int, got {bins!r}")
    for name, v in (("low", low), ("high", high)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1:
            raise InputDataError(f"`{name}` must be a number in [0, 1], got {v!r}")
    if not low < high:
        raise InputDataError(f"`low` must be < `high`, got low={low!r}, high={high!r}")


# ------------------------------------------------------------------------------------------------
# a fitted calibration of P(inside)


@dataclass(frozen=True)
class InsideCalibration:
    """A monotone map of the posterior's ``P = Phi(-mean / std)`` to a calibrated probability.

    Piecewise linear through the points ``(knots[i], values[i])``, which always include
    ``(0, 0)``, ``(low, low)``, ``(high, high)`` and ``(1, 1)``: a cell the posterior is sure
    about stays sure and one it doubts stays in ``[low, high]``, so the calibration moves no
    cell into or out of the non-saturated set (only doubted cells can change side of 1/2).
    ``InsideCalibration()`` is the identity.

    Attributes:
        knots: Interior knots, increasing, strictly inside ``(low, high)``.
        values: Calibrated probabilities at the knots, non-decreasing, in ``[low, high]``.
        low: Smallest non-saturated ``P``.
        high: Largest non-saturated ``P``.
    """

    knots: tuple[float, ...] = ()
    values: tuple[float, ...] = ()
    low: float = 0.02
    high: float = 0.98

    def __post_init__(self) -> None:
        _bins_range(1, self.low, self.high)
        k, v = tuple(self.knots), tuple(self.values)
        if len(k) != len(v):
            raise InputDataError(f"`knots` and `values` differ in length: {len(k)} != {len(v)}")
        for name, t in (("knots", k), ("values", v)):
            if not all(isinstance(x, (int, float)) and math.isfinite(x) for x in t):
                raise InputDataError(f"`{name}` must hold finite numbers, got {t!r}")
        if any(not self.low < x < self.high for x in k) or any(
            b <= a for a, b in zip(k, k[1:], strict=False)
        ):
            raise InputDataError(f"`knots` must increase strictly inside (low, high), got {k!r}")
        if any(not self.low <= x <= self.high for x in v) or any(
            b < a for a, b in zip(v, v[1:], strict=False)
        ):
            raise InputDataError(f"`values` must be non-decreasing in [low, high], got {v!r}")

    def __call__(
        self, mean: torch.Tensor, variance: torch.Tensor, distance: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Calibrated ``P(inside)`` `(..., G)` from the posterior's mean and variance `(..., G)`.

        ``distance`` is ignored (the call signature of :class:`DistanceCalibration`).
        """
        return self.map(inside_probability(mean, variance))

    def map(self, prob: torch.Tensor) -> torch.Tensor:
        """The calibrated probability of the posterior's own ``prob`` `(..., G)`."""
        xs = (0.0, self.low, *self.knots, self.high, 1.0)
        ys = (0.0, self.low, *self.values, self.high, 1.0)
        x = torch.tensor(xs, dtype=prob.dtype, device=prob.device)
        y = torch.tensor(ys, dtype=prob.dtype, device=prob.device)
        i = torch.searchsorted(x, prob.detach().contiguous(), right=True).clamp(1, len(xs) - 1)
        x0, x1, y0, y1 = x[i - 1], x[i], y[i - 1], y[i]
        return y0 + (y1 - y0) * (prob - x0) / (x1 - x0)


def fit_inside_calibration(
    prob: torch.Tensor,
    truth: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    bins: int = 20,
    low: float = 0.02,
    high: float = 0.98,
) -> InsideCalibration:
    """Fit the :class:`InsideCalibration` of the posteriors' ``prob`` on shapes with known insides.

    Isotonic regression on binned data: the non-saturated cells are split into ``bins`` equal
    bins of ``prob`` over ``[low, high]``; each bin's mean ``prob`` becomes a knot and its
    fraction truly inside the value, and adjacent bins that violate the order are pooled
    (weighted by their counts) until the values are non-decreasing. Values are clipped into
    ``[low, high]``. Report the calibration on other shapes than it was fitted on.

    Args:
        prob: ``P(inside) = Phi(-mean / std)`` `(..., G)` of posteriors, pooled over ``...``.
        truth: Bool `(..., G)` true inside masks.
        mask: Optional bool `(..., G)` of the cells that count.
        bins: Number of bins.
        low: Smallest non-saturated ``P``.
        high: Largest non-saturated ``P``.

    Returns:
        The fitted calibration.
    """
    p, t, m = _inputs(prob, truth, mask)
    _bins_range(bins, low, high)
    keep = m & (p >= low) & (p <= high)
    p, t = p[keep].double(), t[keep].double()
    idx = ((p - low) / (high - low) * bins).floor().long().clamp(0, bins - 1)
    cnt, sp, st = _binned(p, t, idx, bins)
    knots, values = [], []
    for c, a, b in _pool_violators(cnt, sp, st):
        k = a / c
        if low < k < high and (not knots or k > knots[-1]):
            knots.append(k)
            values.append(min(max(b / c, low), high))
    for i in range(1, len(values)):  # clipping can only restore the order, never break it
        values[i] = max(values[i], values[i - 1])
    return InsideCalibration(tuple(knots), tuple(values), low, high)


def _pool_violators(cnt, sp, st) -> list[list[float]]:
    """Pool adjacent bins (count, sum of P, number inside) until the fractions inside increase.

    Empty bins are dropped. Returns the pooled ``[count, sum of P, number inside]`` blocks in
    order: the isotonic regression of the fractions inside on the bins.
    """
    blocks = [[float(c), float(a), float(b)] for c, a, b in zip(cnt, sp, st, strict=True) if c > 0]
    pooled: list[list[float]] = []
    for blk in blocks:
        pooled.append(list(blk))
        while len(pooled) > 1 and pooled[-2][2] / pooled[-2][0] > pooled[-1][2] / pooled[-1][0]:
            c, a, b = pooled.pop()
            pooled[-1] = [pooled[-1][0] + c, pooled[-1][1] + a, pooled[-1][2] + b]
    return pooled


def _binned(p: torch.Tensor, t: torch.Tensor, idx: torch.Tensor, bins: int):
    """Per bin ``idx`` in ``[0, bins)``: cells, sum of ``p``, cells inside (float64, CPU)."""
    idx, p, t = idx.cpu(), p.double().cpu(), t.double().cpu()
    z = torch.zeros(bins, dtype=torch.float64)
    return (
        z.scatter_add(0, idx, torch.ones_like(p)),
        z.scatter_add(0, idx, p),
        z.scatter_add(0, idx, t),
    )


def observation_distance(
    points: torch.Tensor,
    query: torch.Tensor,
    mask: torch.Tensor | None = None,
    chunk: int = 1024,
) -> torch.Tensor:
    """Distance of each query point to the nearest observed point, in RMS radii of the points.

    The RMS radius is that of the real points about their centroid (the unit
    :func:`~torch_gpis.gp.estimator.fit_shape` fits in), so the feature does not depend on the
    object's size. It is the second feature of :class:`DistanceCalibration`.

    Args:
        points: Observed surface points `(..., N, d)`.
        query: Query points `(G, d)` (shared) or `(..., G, d)`.
        mask: Optional bool `(..., N)`, True for real points (padding False); >= 2 real ones.
        chunk: Query points per distance block (bounds the `(..., chunk, N)` block; small blocks
            stay in cache: 1024 took a fifth of the time of 65536 for 400 points on a CPU).

    Returns:
        `(..., G)` distances in units of the RMS radius, ``points``' dtype and device.
    """
    check_floating("points", points)
    check_min_dim("points", points, 2, "(..., N, d)")
    check_floating("query", query)
    check_min_dim("query", query, 2, "(..., G, d)")
    _same_place("query", query, "points", points)
    if query.shape[-1] != points.shape[-1]:
        raise ShapeError(f"`query` has d={query.shape[-1]} but `points` d={points.shape[-1]}")
    if not isinstance(chunk, int) or chunk < 1:
        raise InputDataError(f"`chunk` must be a positive int, got {chunk!r}")
    if mask is None:
        mask = torch.ones(points.shape[:-1], dtype=torch.bool, device=points.device)
    elif not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
        raise TypeError(f"`mask` must be a bool tensor of shape (..., N), got {_desc(mask)}")
    elif mask.shape != points.shape[:-1]:
        raise ShapeError(
            f"`mask` must have shape {tuple(points.shape[:-1])}, got {tuple(mask.shape)}"
        )
    if bool((mask.sum(-1) < 2).any()):
        raise InputDataError("`points`: every batch member needs at least 2 real points")
    if not bool(torch.isfinite(points[mask]).all()) or not bool(torch.isfinite(query).all()):
        raise InputDataError("`points` and `query` must be finite (at real points)")
    w = mask.to(points.dtype).unsqueeze(-1)
    center = (points * w).sum(-2, keepdim=True) / w.sum(-2, keepdim=True)
    rms = (((points - center).square().sum(-1, keepdim=True) * w).sum(-2) / w.sum(-2)).sqrt()
    if bool((rms <= 0).any()):
        raise InputDataError("`points`: all real points of some batch member coincide")
    batch = points.shape[:-2]
    # squared distances expanded into a matmul about the centroid (cdist is far slower on the
    # CPU); the rounding, eps times the squared spread, is far below any band edge
    x = points - center
    q = query.expand(batch + query.shape[-2:]) - center
    xx = x.square().sum(-1).masked_fill(~mask, torch.finfo(points.dtype).max).unsqueeze(-2)
    out = []
    for i in range(0, q.shape[-2], chunk):
        qi = q[..., i : i + chunk, :]
        s = (qi.square().sum(-1, keepdim=True) - 2.0 * qi @ x.mT) + xx  # (..., chunk, N)
        out.append(s.amin(-1).clamp_min(0.0).sqrt())
    return torch.cat(out, -1) / rms


@dataclass(frozen=True)
class DistanceCalibration:
    """A calibration of ``P(inside)`` on two features: the posterior's ``P`` and distance.

    The distance is that of the cell to the nearest observed point in RMS radii of the points
    (:func:`observation_distance`). Band ``i`` holds the cells with
    ``edges[i] <= distance < edges[i + 1]`` (the last band is open above); in each band the map
    is piecewise linear through ``(knots[i][j], values[i][j])`` and constant beyond its first
    and last knot. Unlike :class:`InsideCalibration` the saturated cells are not fixed: a band
    whose saturated cells are often wrong (e.g. behind the visible half of a one-sided view)
    maps them into ``[low, high]``, so they count as doubted. Doubted cells stay in
    ``[low, high]``, and a sure cell never becomes sure of the other side (``P > high`` maps to
    at least ``low``, ``P < low`` to at most ``high``), so the map stays non-decreasing in ``P``.

    Attributes:
        edges: Lower edges of the bands, increasing, the first 0.
        knots: Per band its knots, increasing in ``[0, 1]`` (at least one).
        values: Per band the calibrated probabilities at its knots, non-decreasing in ``[0, 1]``.
    """

    edges: tuple[float, ...]
    knots: tuple[tuple[float, ...], ...]
    values: tuple[tuple[float, ...], ...]
    low: float = 0.02
    high: float = 0.98

    def __post_init__(self) -> None:
        _bins_range(1, self.low, self.high)
        e = tuple(self.edges)
        if not e or e[0] != 0 or any(b <= a for a, b in zip(e, e[1:], strict=False)):
            raise InputDataError(f"`edges` must increase from 0, got {e!r}")
        if len(self.knots) != len(e) or len(self.values) != len(e):
            raise InputDataError(
                f"`knots` and `values` need one entry per band ({len(e)}), got "
                f"{len(self.knots)} and {len(self.values)}"
            )
        for k, v in zip(self.knots, self.values, strict=True):
            if len(k) != len(v) or not k:
                raise InputDataError(
                    f"a band's knots and values differ in length or are empty: {k!r}, {v!r}"
                )
            if any(not (isinstance(x, (int, float)) and 0 <= x <= 1) for x in (*k, *v)):
                raise InputDataError(
                    f"knots and values must be numbers in [0, 1], got {k!r}, {v!r}"
                )
            if any(b <= a for a, b in zip(k, k[1:], strict=False)) or any(
                b < a for a, b in zip(v, v[1:], strict=False)
            ):
                raise InputDataError(
                    f"a band's knots must increase and its values not decrease: {k!r}, {v!r}"
                )

    def __call__(
        self, mean: torch.Tensor, variance: torch.Tensor, distance: torch.Tensor
    ) -> torch.Tensor:
        """Calibrated ``P(inside)`` `(..., G)` from mean, variance and distance `(..., G)`."""
        return self.map(inside_probability(mean, variance), distance)

    def map(self, prob: torch.Tensor, distance: torch.Tensor) -> torch.Tensor:
        """The calibrated probability of the posterior's own ``prob`` at ``distance`` `(..., G)`."""
        check_floating("distance", distance)
        _same_place("distance", distance, "prob", prob)
        shape = _shape("distance", distance, prob.shape)
        p, dist = prob.expand(shape), distance.expand(shape)
        if bool((~(dist >= 0)).any()):
            raise InputDataError("`distance` must be >= 0 (no NaN)")
        edges = torch.tensor(self.edges, dtype=dist.dtype, device=dist.device)
        band = torch.searchsorted(edges, dist.detach().contiguous(), right=True) - 1
        out = torch.empty_like(p)
        for i, (k, v) in enumerate(zip(self.knots, self.values, strict=True)):
            sel = band == i
            if bool(sel.any()):
                out[sel] = _interp(p[sel], k, v)
        # doubted cells stay doubted, and a sure cell may become doubted but never sure of the
        # other side: with the band's map non-decreasing, so is the result
        lo, hi = out.clamp_min(self.low), out.clamp_max(self.high)
        return torch.where(
            p > self.high, lo, torch.where(p < self.low, hi, lo.clamp_max(self.high))
        )


def _interp(p: torch.Tensor, knots, values) -> torch.Tensor:
    """Piecewise linear through ``(knots, values)``, constant beyond the end knots."""
    x = torch.tensor(knots, dtype=p.dtype, device=p.device)
    y = torch.tensor(values, dtype=p.dtype, device=p.device)
    if len(knots) == 1:
        return y.expand(p.shape).clone()
    i = torch.searchsorted(x, p.detach().contiguous(), right=True).clamp(1, len(knots) - 1)
    x0, x1, y0, y1 = x[i - 1], x[i], y[i - 1], y[i]
    return y0 + (y1 - y0) * ((p - x0) / (x1 - x0)).clamp(0.0, 1.0)


def fit_distance_calibration(
    prob: torch.Tensor,
    distance: torch.Tensor,
    truth: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    edges: tuple[float, ...] = (0.0, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.6, 1.0),
    bins: int = 20,
    low: float = 0.02,
    high: float = 0.98,
    min_cells: int = 200,
) -> DistanceCalibration:
    """Fit a :class:`DistanceCalibration` on shapes with known insides.

    In each distance band, isotonic regression on ``bins`` equal bins of ``prob`` over
    ``[low, high]`` plus one bin below ``low`` and one above ``high`` (the saturated cells, whose
    fraction inside is what lets the map doubt them); as :func:`fit_inside_calibration`
    otherwise. A band with fewer than ``min_cells`` cells takes the map of the band below it
    (the identity for the first band). Report it on other shapes than it was fitted on.

    Args:
        prob: ``P(inside)`` `(..., G)` of posteriors, pooled over ``...``.
        distance: :func:`observation_distance` of the cells `(..., G)`.
        truth: Bool `(..., G)` true inside masks.
        mask: Optional bool `(..., G)` of the cells that count.
        edges: Lower edges of the distance bands, increasing from 0.
        bins: Bins of ``prob`` in ``[low, high]``.
        low: Upper end of the lower saturated bin.
        high: Lower end of the upper saturated bin.
        min_cells: Fewest cells a band needs for a map of its own.

    Returns:
        The fitted calibration.
    """
    p, t, m = _inputs(prob, truth, mask)
    _bins_range(bins, low, high)
    check_floating("distance", distance)
    dist = distance.expand(_shape("distance", distance, p.shape))
    keep = m & (dist >= 0)
    p, t, dist = p[keep], t[keep], dist[keep]
    inner = ((p - low) / (high - low) * bins).floor().long().clamp(0, bins - 1) + 1
    idx = torch.where(p < low, 0, torch.where(p > high, bins + 1, inner))
    e = torch.tensor(tuple(edges), dtype=dist.dtype, device=dist.device)
    band = torch.searchsorted(e, dist.contiguous(), right=True) - 1
    knots, values = [], []
    for i in range(len(edges)):
        sel = band == i
        if int(sel.sum()) < min_cells:
            knots.append(knots[-1] if knots else (0.0, 1.0))
            values.append(values[-1] if values else (0.0, 1.0))
            continue
        cnt, sp, st = _binned(p[sel], t[sel], idx[sel], bins + 2)
        k, v = [], []
        for c, a, b in _pool_violators(cnt, sp, st):
            if not k or a / c > k[-1]:
                k.append(min(max(a / c, 0.0), 1.0))
                y = min(max(b / c, 0.0), 1.0)
                v.append(min(max(y, low), high) if low <= k[-1] <= high else y)
        for j in range(1, len(v)):  # clipping the doubted knots can only keep the order
            v[j] = max(v[j], v[j - 1])
        knots.append(tuple(k))
        values.append(tuple(v))
    return DistanceCalibration(
        tuple(float(x) for x in edges), tuple(knots), tuple(values), low, high
    )


#: What a fit observed, the first part of a :data:`FIT_SHAPE_CALIBRATION` key: points and normals
#: all round the object, points only, or points and normals from one side (the half of the
#: surface that faces one viewing direction, as from a single camera).
VIEWS = ("normals", "points", "one-sided")

#: The second part of a key: the fewest points of each bucket. The buckets split the counts the
#: maps were fitted at (25, 50, 100, 200, 400) at their geometric midpoints.
BUCKETS = (0, 35, 71, 141, 283)


def calibration_key(normals: bool, points: int, one_sided: bool = False) -> tuple[str, int]:
    """The :data:`FIT_SHAPE_CALIBRATION` key of a fit: ``(view, fewest points of its bucket)``.

    Args:
        normals: Whether the fit observed normals.
        points: Number of surface points it observed (>= 0).
        one_sided: Whether they come from one side only. Without normals there is no one-sided
            map (not measured): such fits get the points-only maps.

    Returns:
        ``(view, bucket)`` with ``view`` in :data:`VIEWS` and ``bucket`` in :data:`BUCKETS`.
    """
    if isinstance(points, bool) or not isinstance(points, int) or points < 0:
        raise InputDataError(f"`points` must be an int >= 0, got {points!r}")
    view = ("one-sided" if one_sided else "normals") if normals else "points"
    return view, max(b for b in BUCKETS if b <= points)


#: Package data file of :data:`FIT_SHAPE_CALIBRATION` (the ``calibration.json`` that
#: ``python scripts/bench_poisson.py --fit-from`` writes).
MAPS_FILE = "calibration_maps.json"


def load_calibration_maps(
    text: str,
) -> dict[tuple[str, int], InsideCalibration | DistanceCalibration]:
    """Maps keyed by :func:`calibration_key` from a ``calibration.json`` text.

    The file holds ``{"calibration": {"view/bucket": {"knots": [...], "values": [...], "low": .,
    "high": .}}}`` (and, for the record, the meshes the maps were fitted on); an entry with
    ``"edges"`` (and a list of knots and one of values per band) is a
    :class:`DistanceCalibration`.
    """
    maps = {}
    for key, v in json.loads(text)["calibration"].items():
        view, bucket = key.split("/")
        lo, hi = float(v["low"]), float(v["high"])
        if "edges" in v:
            cal = DistanceCalibration(
                tuple(v["edges"]),
                tuple(tuple(k) for k in v["knots"]),
                tuple(tuple(x) for x in v["values"]),
                lo,
                hi,
            )
        else:
            cal = InsideCalibration(tuple(v["knots"]), tuple(v["values"]), lo, hi)
        maps[(view, int(bucket))] = cal
    return maps


#: The calibrations of :func:`~torch_gpis.gp.estimator.fit_shape`'s posteriors, keyed by
#: :func:`calibration_key`: one :class:`DistanceCalibration` per view and bucket (each cell's
#: :func:`observation_distance` is its second feature), fitted by
#: :func:`fit_distance_calibration` on pybullet_data meshes that the benchmark does not report,
#: random_urdfs 000, 006, 008 and 010 at 0.1 m (3 draws per count, the bucket's count:
#: ``python scripts/bench_poisson.py --tune``, then ``--fit-from``; its ``calibration.json`` is
#: :data:`MAPS_FILE`). Reported on other meshes in docs/experiments.md. Read them through
#: :func:`fit_shape_calibration`; call them with the distances,
#: ``cal(mean, var, observation_distance(points, grid))``.
FIT_SHAPE_CALIBRATION: dict[tuple[str, int], InsideCalibration | DistanceCalibration] = (
    load_calibration_maps(resources.files(__package__).joinpath(MAPS_FILE).read_text())
)


def fit_shape_calibration(
    normals: bool, points: int, one_sided: bool = False
) -> InsideCalibration | DistanceCalibration:
    """The :data:`FIT_SHAPE_CALIBRATION` map of a fit (arguments as :func:`calibration_key`)."""
    return FIT_SHAPE_CALIBRATION[calibration_key(normals, points, one_sided)]
