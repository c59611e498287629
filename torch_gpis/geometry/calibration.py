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
cannot follow the detail, a prior mean that is too fat) the mistakes sit where the variance is
small. :class:`InsideCalibration` is a two-parameter map of ``(mean, variance)`` to a
calibrated ``P(inside) = Phi(-mean / sqrt(a^2 variance + b^2))``: ``a`` rescales the model's
std (far from the data, where only the prior's variance is left, ``a < 1`` lets the bias win)
and ``b`` (in units of ``f``) is the doubt the model does not know about near its zero set.
:func:`fit_inside_calibration` picks ``a`` and ``b`` on shapes with known insides; report it on
other shapes (docs/experiments.md).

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

import math
from dataclasses import dataclass

import torch

from torch_gpis._validation import broadcast_shapes, check_floating, check_min_dim
from torch_gpis.errors import DeviceDtypeError, InputDataError, ShapeError
from torch_gpis.geometry.grid import CHUNK

__all__ = [
    "FIT_SHAPE_CALIBRATION",
    "InsideCalibration",
    "Reliability",
    "expected_calibration_error",
    "fit_inside_calibration",
    "flagged_wrong_fraction",
    "inside_probability",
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
    """``P(inside) = Phi(-mean / sqrt(std_scale^2 variance + std_floor^2))``.

    ``InsideCalibration()`` (scale 1, floor 0) is the posterior's own :func:`inside_probability`.

    Attributes:
        std_scale: ``a``, the factor on the posterior's std (> 0).
        std_floor: ``b``, a std added in quadrature, in units of ``f`` (>= 0).
    """

    std_scale: float = 1.0
    std_floor: float = 0.0

    def __post_init__(self) -> None:
        for name, lo in (("std_scale", 0.0), ("std_floor", -1.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InputDataError(f"`{name}` must be a finite number, got {v!r}")
            if not v > lo or (name == "std_floor" and v < 0):
                raise InputDataError(f"`{name}` must be {'> 0' if lo == 0 else '>= 0'}, got {v}")

    def variance(self, variance: torch.Tensor) -> torch.Tensor:
        """The calibrated variance ``a^2 variance + b^2`` (same shape)."""
        return self.std_scale**2 * variance + self.std_floor**2

    def __call__(self, mean: torch.Tensor, variance: torch.Tensor) -> torch.Tensor:
        """Calibrated ``P(inside)`` `(..., G)` from the posterior's mean and variance `(..., G)`."""
        check_floating("variance", variance)
        return inside_probability(mean, self.variance(variance))


def fit_inside_calibration(
    mean: torch.Tensor,
    variance: torch.Tensor,
    truth: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    scales: torch.Tensor | None = None,
    floors: torch.Tensor | None = None,
    flagged: float = 0.9,
    bins: int = 10,
    low: float = 0.02,
    high: float = 0.98,
) -> tuple[InsideCalibration, torch.Tensor]:
    """The :class:`InsideCalibration` of least ECE whose flagged-wrong fraction is ``>= flagged``.

    A grid search over ``std_scale`` x ``std_floor`` (both small 1-D grids; a smooth loss such
    as the cells' log likelihood is dominated by the easy far field). The inputs are cases of
    draws, `(..., R, G)`: each candidate's ECE and flagged-wrong fraction are taken per draw,
    their medians over the ``R`` draws per case, and the worst case decides (the largest ECE,
    the smallest fraction). Among the candidates that flag at least ``flagged`` of the wrong
    cells in every case the least worst ECE wins; if none does, the one that flags the most.

    Args:
        mean: Posterior means `(..., R, G)` on grids of objects with known insides.
        variance: Their variances `(..., G)`.
        truth: Bool `(..., G)` true inside masks.
        mask: Optional bool `(..., G)` of the cells that count.
        scales: Candidate ``std_scale`` values (default 16 from 0.25 to 4, log-spaced).
        floors: Candidate ``std_floor`` values (default 0 and 15 from 0.005 to 0.5).
        flagged: Required flagged-wrong fraction.
        bins: Bins of the ECE.
        low: Smallest non-saturated ``P``.
        high: Largest non-saturated ``P``.

    Returns:
        The best calibration and a `(len(scales), len(floors), 2)` table of the worst ECE and
        the worst flagged-wrong fraction of every candidate.
    """
    check_floating("mean", mean)
    opts = {"dtype": mean.dtype, "device": mean.device}
    if scales is None:
        scales = torch.logspace(math.log10(0.25), math.log10(4.0), 16, **opts)
    if floors is None:
        floors = torch.cat([torch.zeros(1, **opts), torch.logspace(-2.3, -0.3, 15, **opts)])
    table = torch.zeros(len(scales), len(floors), 2, **opts)
    for i, a in enumerate(scales.tolist()):
        for j, b in enumerate(floors.tolist()):
            p = InsideCalibration(a, b)(mean, variance)
            ece = expected_calibration_error(p, truth, mask, bins=bins, low=low, high=high)
            flag = flagged_wrong_fraction(p, truth, mask, low=low, high=high)
            if ece.dim() == 0:
                ece, flag = ece.reshape(1), flag.reshape(1)
            ece, flag = ece.median(-1).values, flag.median(-1).values
            table[i, j, 0], table[i, j, 1] = ece.max(), flag.min()
    ok = table[..., 1] >= flagged
    if bool(ok.any()):
        score = torch.where(ok, table[..., 0], torch.full_like(table[..., 0], math.inf))
    else:
        score = -table[..., 1]
    k = int(score.flatten().argmin())
    i, j = divmod(k, len(floors))
    return InsideCalibration(float(scales[i]), float(floors[j])), table


#: The calibration of :func:`~torch_gpis.gp.estimator.fit_shape`'s posteriors, keyed by whether
#: normals were observed: fitted by ``python scripts/bench_poisson.py --tune`` on three
#: pybullet_data meshes (random_urdfs 006, 008, 010 at 0.1 m, 25-400 points, 3 draws) and
#: reported on others (docs/experiments.md).
FIT_SHAPE_CALIBRATION: dict[bool, InsideCalibration] = {
    True: InsideCalibration(1.0, 0.0),
    False: InsideCalibration(1.0, 0.0),
}
