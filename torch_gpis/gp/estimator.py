"""One-call shape estimation: :func:`fit_shape` picks the GP's hyperparameters from the data.

What it does, batched over the leading dimensions:

1. **Normalise.** Points are centred on their centroid and divided by their RMS distance from it
   (``scale``), so an object 10 cm across and one 2 units across give the same problem; every
   hyperparameter below is fitted in these units and mapped back, so the returned posterior lives
   in the caller's coordinates and ``fit_shape(a * x)`` at ``a * q`` equals ``fit_shape(x)`` at
   ``q`` (up to round-off).
2. **Marginal likelihood.** Length scale ``l``, signal variance ``s2`` and the points' location
   noise are fitted by Adam on the negative log marginal likelihood (log space, constant bias 1,
   one set per batch member) on an evenly spread subset of at most ``fit_points`` observations
   (the subset keeps a step at milliseconds; the final posterior uses every observation).
   The gradient a unit normal implies is tied to them, ``normal_scale = m_d sqrt(s2) / l`` with
   ``m_d = E|N(0, I_d)|`` (the prior's mean slope on its zero set), so slope, length scale and
   bias agree by construction, and the likelihood of the *unit* normals includes the Jacobian
   ``normal_scale^(d N)`` of reading them as gradients. Both are needed: with the slope free,
   or without the Jacobian, the likelihood runs to a vanishing slope and a length scale at its
   upper bound (observed: bunny and duck at 0.1 m). ``normal_std`` (direction noise of the
   normals) is fixed, 0.1 by default: fitted (``normal_std=None``) it absorbs the mismatch
   between the single slope and the true one and the normals lose their weight (measurements:
   docs/experiments.md).
3. **Keep the interior solid** (``remedy``). A constant bias with ``l`` shorter than the object
   lets the inside drift back to the bias, so the estimate becomes a hollow shell. Two remedies
   and the baseline:

   * ``"ellipsoid"`` (default): the prior mean is a bounded ellipsoid potential fitted to the
     points' first two moments (:class:`~torch_gpis.gp.prior_mean.EllipsoidMean`, ``-1`` deep
     inside, ``+1`` far away, slope ``normal_scale`` on its surface); the GP models the
     residual, and its hyperparameters are refitted with this mean (a second Adam stage with
     the ellipsoid's slope frozen at the first stage's ``normal_scale``).
   * ``"pseudo"``: Williams & Fitzgibbon-style pseudo-observations with the constant bias:
     one inward off-surface point per normal, at depth ``l / 2`` with the value the observed slope
     implies, and the centroid with value ``-1``.
   * ``"none"``: the plain constant bias (for comparison).

   How the three compare on a ball, the bunny and the duck: docs/experiments.md.
   From points without normals the slope is not identified and the likelihood of the all-zero
   surface values prefers ever longer length scales (a smooth residual that overshoots: the
   estimate swells beyond the points). The fit then caps ``l`` at half the RMS radius
   (``_POINTS_ONLY_MAX_L``; the optimum sits at the cap, so this *is* the length scale
   without normals; measurements: docs/experiments.md).

Scale of noise arguments: ``point_std`` is in the caller's length unit (metres), ``normal_std``
is per component of the unit normal; each is fitted when given as ``None``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from torch_gpis._validation import check_floating, check_mask, check_min_dim, check_normals
from torch_gpis.errors import InputDataError
from torch_gpis.gp.gpis import GPIS, Posterior
from torch_gpis.gp.kernels import SquaredExponential, StationaryKernel
from torch_gpis.gp.prior_mean import fit_ellipsoid

REMEDIES = ("ellipsoid", "pseudo", "none")

# Bounds (normalised units, RMS radius 1) that keep the Adam search away from degenerate fits:
# a length scale far below the point spacing or far above the object explains nothing.
_LOG_L = (math.log(0.05), math.log(5.0))
_MIN_POINT_STD = 1e-4  # relative to the object's RMS radius
_MIN_NORMAL_STD = 1e-3
_MIN_VALUE_NOISE = 1e-4  # value-noise variance floor (f units; the bias is 1)
_PSEUDO_NOISE = 0.05  # value-noise variance of the invented pseudo-observations
_POINTS_ONLY_MAX_L = 0.5  # length-scale cap without normals (RMS radii; see the module docs)


@dataclass
class ShapeFit:
    """What :func:`estimate_shape` returns; lengths are in the caller's units.

    Attributes:
        posterior: The GP posterior on all observations (and pseudo-observations), detached.
        length_scale: Kernel length scale `(...)`.
        variance: Signal variance `(...)`.
        normal_scale: Gradient magnitude a unit normal implies `(...)` (1 / length unit).
        point_std: Location noise of the points `(...)` (length unit).
        normal_std: Noise per component of a unit normal `(...)`.
        center: Centroid `(..., d)` used to normalise.
        scale: RMS distance of the points from it `(...)`.
        history: Negative log marginal likelihood (summed over the batch) per Adam step.
    """

    posterior: Posterior
    length_scale: torch.Tensor
    variance: torch.Tensor
    normal_scale: torch.Tensor
    point_std: torch.Tensor
    normal_std: torch.Tensor
    center: torch.Tensor
    scale: torch.Tensor
    history: list[float] = field(default_factory=list)


def mean_slope(d: int) -> float:
    """``E|g|`` for ``g ~ N(0, I_d)``: the mean gradient norm of a unit-variance, unit-length GP.

    The prior's gradient is ``N(0, s2 / l^2 I)`` and independent of its value, so a surface of
    ``GP(1, s2, l)`` has a slope of ``sqrt(s2) / l`` times this on average: the gradient a unit
    normal implies. Tying ``normal_scale`` to it is what makes slope, length scale and bias agree;
    left free, the marginal likelihood drives the slope to 0 (a zero gradient matches the prior
    mean of the gradient best, and surface values say nothing about the slope).
    """
    return math.sqrt(2.0) * math.exp(math.lgamma((d + 1) / 2) - math.lgamma(d / 2))


def _value_noise(c: torch.Tensor, ps: torch.Tensor) -> torch.Tensor:
    """Value-noise variance of a point with location noise ``ps``: ``(c ps)^2`` plus a floor.

    The floor is in units of ``f`` (whose scale the bias fixes): without it a vanishing slope
    ``c`` would make the values noise-free and a very long length scale fit them exactly.
    """
    return (c * ps).square() + _MIN_VALUE_NOISE


def _check(points, normals, mask):
    check_floating("points", points)
    check_min_dim("points", points, 2, "(..., N, d)")
    lead = points.shape[:-1]
    mask = check_mask("mask", mask, lead, points)
    if bool((mask.sum(-1) < 2).any()):
        raise InputDataError("`points`: every batch member needs at least 2 real points")
    if not bool(torch.isfinite(points).logical_or(~mask.unsqueeze(-1)).all()):
        raise InputDataError("`points` holds NaN or inf at unmasked entries")
    if normals is not None:
        check_normals(normals, points)
    return mask


def _subset(points, normals, mask, m: int):
    """Evenly spread ``m`` of each member's real observations (masked when it has fewer)."""
    order = torch.sort((~mask).to(torch.int8), dim=-1, stable=True).indices  # real ones first
    n = mask.sum(-1, keepdim=True)  # (..., 1)
    k = torch.arange(m, device=points.device)
    pick = torch.where(n >= m, k * n // m, torch.minimum(k, n - 1))  # (..., m)
    idx = torch.gather(order, -1, pick)
    sub_mask = (k < n).expand(idx.shape)
    d = points.shape[-1]
    take = idx.unsqueeze(-1).expand(idx.shape + (d,))
    p = torch.gather(points, -2, take)
    nr = None if normals is None else torch.gather(normals, -2, take)
    return p, nr, sub_mask


def _opt_param(value, default: float, batch, opts) -> tuple[torch.Tensor, bool]:
    """Log of a noise parameter, broadcast to the batch; fitted iff ``value`` is None."""
    if value is None:
        return torch.full(batch, math.log(default), **opts).requires_grad_(True), True
    t = torch.as_tensor(value, **opts)
    if not bool(torch.isfinite(t).all()) or bool((t <= 0).any()):
        raise InputDataError(f"noise standard deviations must be finite and > 0, got {value}")
    return torch.broadcast_to(t.log(), batch).clone(), False


def estimate_shape(
    points: torch.Tensor,
    normals: torch.Tensor | None = None,
    *,
    mask: torch.Tensor | None = None,
    remedy: str = "ellipsoid",
    point_std: float | torch.Tensor | None = None,
    normal_std: float | torch.Tensor | None = 0.1,
    kernel_class: type[StationaryKernel] = SquaredExponential,
    fit_points: int = 48,
    steps: int = 60,
    lr: float = 0.1,
    length_scale: float = 0.5,
) -> ShapeFit:
    """Fit the GP's hyperparameters to surface points (and normals) and condition on them.

    Args:
        points: Surface points `(..., N, d)`, any unit (metres, or unit-sized objects).
        normals: Outward unit normals `(..., N, d)` or None.
        mask: `(..., N)` bool, True for real observations (padding False); at least 2 real.
        remedy: ``"ellipsoid"``, ``"pseudo"`` or ``"none"`` (see the module docs).
        point_std: Location noise `(...)` in the points' unit; fitted when None.
        normal_std: Noise per component of a unit normal `(...)`; fitted when None.
        kernel_class: Kernel (a :class:`StationaryKernel` subclass).
        fit_points: Observations per member used for the marginal likelihood.
        steps: Adam steps (0 keeps the initial guess).
        lr: Adam learning rate in log space.
        length_scale: Initial length scale, relative to the points' RMS radius.

    Returns:
        A :class:`ShapeFit`.
    """
    if remedy not in REMEDIES:
        raise ValueError(f"`remedy` must be one of {REMEDIES}, got {remedy!r}")
    if not isinstance(fit_points, int) or fit_points < 1:
        raise ValueError(f"`fit_points` must be a positive int, got {fit_points!r}")
    if not isinstance(steps, int) or steps < 0:
        raise ValueError(f"`steps` must be a non-negative int, got {steps!r}")
    mask = _check(points, normals, mask)
    batch, d = points.shape[:-2], points.shape[-1]
    opts = {"dtype": points.dtype, "device": points.device}
    w = mask.to(points.dtype).unsqueeze(-1)
    zero = torch.zeros((), **opts)
    x = torch.where(mask.unsqueeze(-1), points, zero)
    n = (
        torch.where(mask.unsqueeze(-1), normals, zero + 1.0 / d**0.5)
        if normals is not None
        else None
    )
    center = (x * w).sum(-2) / w.sum(-2)
    scale = (((x - center.unsqueeze(-2)) ** 2).sum(-1, keepdim=True) * w).sum(-2).squeeze(-1)
    scale = (scale / w.sum((-2, -1))).sqrt()
    if bool((scale <= 0).any()):
        raise InputDataError("`points`: all real points of some batch member coincide")
    xn = (x - center.unsqueeze(-2)) / scale[..., None, None]

    p_sub, n_sub, m_sub = _subset(xn, n, mask, min(fit_points, points.shape[-2]))
    raw = {
        "l": torch.full(batch, math.log(length_scale), **opts).requires_grad_(True),
        "s2": torch.zeros(batch, **opts).requires_grad_(True),
    }
    # point_std is given in the caller's unit; the fit works relative to the RMS radius
    ps_given = None if point_std is None else torch.as_tensor(point_std, **opts) / scale
    raw["ps"], fit_ps = _opt_param(ps_given, 0.01, batch, opts)
    raw["ns"], fit_ns = _opt_param(normal_std, 0.1, batch, opts)
    if normals is None:
        fit_ns = False
    free = [raw["l"], raw["s2"]] + [raw[k] for k, f in (("ps", fit_ps), ("ns", fit_ns)) if f]

    # from points alone the likelihood prefers ever longer, smoother fits (nothing fixes the
    # slope), which overshoot beyond the points: cap l at half the object's RMS radius there
    log_l = _LOG_L if normals is not None else (_LOG_L[0], math.log(_POINTS_ONLY_MAX_L))

    def hyper(p):
        ls = p["l"].clamp(*log_l).exp()
        s2 = p["s2"].exp()
        c = mean_slope(d) * s2.sqrt() / ls
        ps = (p["ps"].exp() ** 2 + _MIN_POINT_STD**2).sqrt()
        ns = (p["ns"].exp() ** 2 + _MIN_NORMAL_STD**2).sqrt()
        return ls, s2, c, ps, ns

    def condition(xs, ns_, ms, p, unit, tau=None):
        """Posterior in units where the object's RMS radius is ``unit`` (1: normalised).

        ``tau`` (normalised, fixed): use the ellipsoid prior mean with that slope length.
        """
        ls, s2, c, ps, ns = hyper(p)
        kern = kernel_class(length_scale=ls * unit, variance=s2)
        c_u = c / unit
        prior = 1.0 if tau is None else fit_ellipsoid(xs, ms, tau * unit)
        # a location error dx moves f by about slope * dx: value noise (c ps)^2
        kw = {"point_noise": _value_noise(c, ps).unsqueeze(-1), "normal_scale": c_u, "mask": ms}
        if ns_ is not None:
            kw["normal_noise"] = (c_u * ns).square().unsqueeze(-1)
        return GPIS(kern, prior).condition(xs, ns_, **kw)

    # the data are unit normals n, modelled as gradients c n: their density carries the
    # Jacobian c^(d N_n), without which the likelihood always prefers the slope c -> 0
    n_grad = 0.0 if normals is None else d * m_sub.to(points.dtype).sum(-1)
    history = []

    def adam(tau=None):
        opt = torch.optim.Adam(free, lr=lr)
        for _ in range(steps):
            opt.zero_grad()
            lml = condition(p_sub, n_sub, m_sub, raw, 1.0, tau).log_marginal_likelihood()
            loss = -(lml + n_grad * hyper(raw)[2].log()).sum()
            loss.backward()
            opt.step()
            history.append(float(loss.detach()))

    adam()
    tau = None
    if remedy == "ellipsoid":
        # Stage 2: refit l, s2 and noise *with* the shaped mean, whose slope length is frozen at
        # stage 1's 1 / normal_scale (capped at the RMS radius: from points alone the slope is
        # not identified). Hyperparameters of the constant-bias model do not suit the residual:
        # from dense points only they are long and smooth, and a smooth GP fitted to the
        # ellipsoid's misfit extrapolates wildly (bunny, 200 points: similarity -3.5).
        # Left free, the frozen slope would run to the flat optimum f = 0.
        c1 = hyper({k: v.detach() for k, v in raw.items()})[2]
        tau = torch.minimum(1.0 / c1, torch.ones_like(c1))
        adam(tau)

    with torch.no_grad():
        fin = {k: v.detach() for k, v in raw.items()}
        ls, s2, c, ps, ns = hyper(fin)
        unit = scale
        if remedy == "pseudo":
            post = _pseudo_posterior(x, n, mask, center, fin, hyper, unit, kernel_class)
        else:
            post = condition(x, n, mask, fin, unit, tau)
    return ShapeFit(
        posterior=post,
        length_scale=ls * scale,
        variance=s2,
        normal_scale=c / scale,
        point_std=ps * scale,
        normal_std=ns,
        center=center,
        scale=scale,
        history=history,
    )


def _pseudo_posterior(x, n, mask, center, p, hyper, unit, kernel_class) -> Posterior:
    """Constant bias plus inward off-surface points (along normals) and the centroid."""
    ls, s2, c, ps, ns = hyper(p)
    c_u, depth = c / unit, 0.5 * ls * unit  # (...,): slope per unit, offset in the caller's unit
    opts = {"dtype": x.dtype, "device": x.device}
    zeros_n = torch.zeros(mask.shape, **opts)
    pts, vals, msk, nmask = [x], [zeros_n], [mask], [mask]
    noise = [_value_noise(c, ps).unsqueeze(-1).expand(mask.shape)]
    nrm = [n] if n is not None else None
    if n is not None:
        pts.append(x - depth[..., None, None] * n)
        vals.append((-c_u * depth).unsqueeze(-1).expand(mask.shape))
        msk.append(mask)
        nmask.append(torch.zeros_like(mask))
        noise.append(torch.full(mask.shape, _PSEUDO_NOISE, **opts))
        nrm.append(n)
    batch = mask.shape[:-1]
    pts.append(center.unsqueeze(-2))
    vals.append(torch.full(batch + (1,), -1.0, **opts))
    msk.append(torch.ones(batch + (1,), dtype=torch.bool, device=x.device))
    nmask.append(torch.zeros(batch + (1,), dtype=torch.bool, device=x.device))
    noise.append(torch.full(batch + (1,), _PSEUDO_NOISE, **opts))
    if nrm is not None:
        nrm.append(torch.full(batch + (1, x.shape[-1]), x.shape[-1] ** -0.5, **opts))
    kw = {
        "point_noise": torch.cat(noise, -1),
        "mask": torch.cat(msk, -1),
        "values": torch.cat(vals, -1),
        "normal_scale": c_u,
    }
    if n is not None:
        kw["normal_noise"] = (c_u * ns).square().unsqueeze(-1)
        kw["normal_mask"] = torch.cat(nmask, -1)
    kern = kernel_class(length_scale=ls * unit, variance=s2)
    return GPIS(kern, 1.0).condition(
        torch.cat(pts, -2), None if nrm is None else torch.cat(nrm, -2), **kw
    )


def fit_shape(points: torch.Tensor, normals: torch.Tensor | None = None, **kwargs) -> Posterior:
    """Estimate a shape from surface points and optional normals in one call.

    Hyperparameters (length scale, signal variance, noise, and the gradient a unit normal
    implies) come from the marginal likelihood in normalised coordinates, so the answer is the
    same up to scale for objects in metres or in units; the interior is kept solid by a shaped
    prior mean (see the module docs and :func:`estimate_shape` for the keywords).

    Args:
        points: Surface points `(..., N, d)`.
        normals: Outward unit normals `(..., N, d)` or None.
        **kwargs: Keywords of :func:`estimate_shape` (``mask``, ``remedy``, ``point_std``, ...).

    Returns:
        The :class:`~torch_gpis.gp.Posterior` (batch shape `(...)`), a potential in the points'
        coordinates.
    """
    return estimate_shape(points, normals, **kwargs).posterior
