"""One-call shape estimation: :func:`fit_shape` picks the GP's hyperparameters from the data.

What it does, batched over the leading dimensions:

1. **Normalise.** Points are centred on their centroid and divided by their RMS distance from it
   (``scale``), so an object 10 cm across and one 2 units across give the same problem; every
   hyperparameter below is fitted in these units and mapped back, so the returned posterior lives
   in the caller's coordinates and ``fit_shape(a * x)`` at ``a * q`` equals ``fit_shape(x)`` at
   ``q`` (up to round-off).
2. **Marginal likelihood.** Length scale ``l``, signal variance ``s2`` and the points' location
   noise are fitted by the library's fitter (:func:`~torch_gpis.gp.fit.fit_hyperparameters`,
   Adam on the negative log marginal likelihood until it settles, constant bias 1, one set per
   batch member) on an evenly spread subset of at most ``fit_points`` observations (the subset
   keeps a step at milliseconds; the final posterior uses every observation). ``l`` moves in
   a smooth interval on the log scale (:class:`~torch_gpis.gp.constraints.Interval`) that keeps
   the search away from degenerate fits. The gradient a unit normal implies is tied to them,
   ``normal_scale = m_d sqrt(s2) / l`` with ``m_d = E|N(0, I_d)|`` (the prior's mean slope on
   its zero set), so slope, length scale and bias agree by construction, and the likelihood of
   the *unit* normals includes the Jacobian ``normal_scale^(d N)`` of reading them as
   gradients. Both are needed: with the slope free, or without the Jacobian, the likelihood
   runs to a vanishing slope and a length scale at its upper bound (observed: bunny and duck
   at 0.1 m). ``normal_std`` (direction noise of the
   normals) is fixed, 0.1 by default: fitted (``normal_std=None``) it absorbs the mismatch
   between the single slope and the true one and the normals lose their weight (measurements:
   docs/experiments.md).
3. **Keep the interior solid** (``remedy``). A constant bias with ``l`` shorter than the object
   lets the inside drift back to the bias, so the estimate becomes a hollow shell. Two remedies
   and the baseline:

   * ``"ellipsoid"`` (default): the prior mean is a bounded ellipsoid potential fitted to the
     points' first two moments (:class:`~torch_gpis.gp.prior_mean.EllipsoidMean`, ``-1`` deep
     inside, ``+1`` far away, slope ``normal_scale`` on its surface); the GP models the
     residual, and its hyperparameters are refitted with this mean (a second fit with the
     ellipsoid's slope frozen at the first fit's ``normal_scale``).
   * ``"pseudo"``: Williams & Fitzgibbon-style pseudo-observations with the constant bias:
     one inward off-surface point per normal, at depth ``l / 2`` with the value the observed slope
     implies, and the centroid with value ``-1``.
   * ``"none"``: the plain constant bias (for comparison).

   How the three compare on a ball, the bunny and the duck: docs/experiments.md.
   From points without normals the slope is not identified and the likelihood of the all-zero
   surface values prefers ever longer length scales (a smooth residual that overshoots: the
   estimate swells beyond the points). The fit then bounds ``l`` by half the RMS radius
   (``EstimatorConfig.points_only_max_length_scale``; the optimum runs up to the bound, so
   this *is* the length scale without normals; the leave-one-out objective runs as far, and
   a per-draw oracle choice of the length scale would gain under 0.01 on average:
   docs/experiments.md). Normals
   from one side leave it as unidentified (the long scale runs to its bound, and the estimate
   swells behind the seen half); ``fit_shape`` recognises them by their mean, far from zero,
   and bounds ``l`` the same way (``EstimatorConfig.one_sided_max_length_scale``).

4. **Free space** (``free_points``, optional): points a depth sensor saw through are value
   observations ``tanh(normal_scale * distance) > 0`` (:mod:`torch_gpis.gp.free_space`), added
   to the fitted posterior by one update. From one side the fit otherwise claims a blob beside
   and behind the seen half of a thin object that no surface point contradicts (a rod of
   2 x 10 x 2 cm from 50-400 points: similarity 0.04-0.16 from its seen half, 0.25-0.42 with
   200 free points of the view; docs/experiments.md).

Scale of noise arguments: ``point_std`` is in the caller's length unit (metres), ``normal_std``
is per component of the unit normal; each is fitted when given as ``None``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from torch_gpis._masks import true_first
from torch_gpis._validation import (
    broadcast_arg,
    check_floating,
    check_mask,
    check_min_dim,
    check_normals,
    check_same_device_dtype,
)
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.gp.constraints import Interval, Positive
from torch_gpis.gp.fit import FitConfig, FitResult, condition_tied, fit_hyperparameters, mean_slope
from torch_gpis.gp.free_space import add_free_space, free_space_values, nearest_distance
from torch_gpis.gp.gpis import GPIS, Posterior
from torch_gpis.gp.kernels import (
    Matern52,
    SquaredExponential,
    StationaryKernel,
    TwoScaleMatern52,
)
from torch_gpis.gp.prior_mean import fit_ellipsoid

REMEDIES = ("ellipsoid", "pseudo", "none")


@dataclass(frozen=True)
class EstimatorConfig:
    """Tuned settings of :func:`estimate_shape`, lengths relative to the points' RMS radius.

    Attributes:
        min_length_scale: Lower end of ``l``'s interval: far below the point spacing a length
            scale explains nothing.
        max_length_scale: Upper end with normals: far above the object it explains nothing.
        points_only_max_length_scale: Upper end without normals; there the likelihood runs to
            the bound, so this is the length scale (0.5 swells far less than 1.0 on the bunny,
            the duck and a box: docs/experiments.md).
        init_length_scale: Start of ``l`` (the middle of the interval on the log scale).
        init_point_std: Start of the fitted location noise.
        min_point_std: Floor of the location noise, keeps nearly coincident points well posed.
            ``fit_shape`` raises it to 0.02 from points only: there the likelihood explains a
            sensor's noise as shape (the fitted noise runs to this floor on noisy points too),
            and the interpolated noise wrecks the estimate at density (docs/experiments.md).
        min_normal_std: Floor of the noise per normal component, same reason.
        min_value_noise: Floor of the value-noise variance (units of ``f``, the bias is 1):
            without it a vanishing slope makes the values exact.
        pseudo_noise: Value-noise variance of the invented pseudo-observations (``"pseudo"``):
            they are guesses, so they must bend to the real observations.
        fit_points: Observations per member in the likelihood (an evenly spread subset keeps
            a step at milliseconds; the final posterior uses all of them).
        one_sided_max_length_scale: Upper end with normals from one side, or None for
            ``max_length_scale`` always. From one side the likelihood runs the length scale to
            its bound (0.6-1.0 RMS radii on the tuning meshes) and the estimate swells behind
            the seen half; ``fit_shape`` bounds it as from points only (docs/experiments.md).
        one_sided_resultant: Normals count as one-sided when the length of their mean exceeds
            this and ``2.6 / sqrt(N)`` (all round it is about ``1 / sqrt(N)``: at most 0.42 at
            25 points and 0.32 at 50 in the benchmark's draws; from one side about 0.5, at
            least 0.38).
        max_iterations: Adam steps per fit at most. On 48 points a fit settles (``rtol``)
            after 35-150 steps; running the first fit past 60 steps costs the ``"pseudo"``
            and ``"none"`` remedies up to 0.02 similarity on the bunny (the default
            ``"ellipsoid"`` is unchanged), so 60 stays the cap.
        lr: Adam step on the raw parameters (log scale: 10 % changes).
        rtol: Relative change of the loss below which a fit counts as settled (with
            ``patience`` such steps in a row it stops before the cap).
        patience: Settled steps in a row before a fit stops.
        objective: What each fit maximises, ``"marginal"`` (the log marginal likelihood) or
            ``"loo"`` (the leave-one-out log predictive density; from points only it runs the
            length scale as far, docs/experiments.md).
    """

    min_length_scale: float = 0.05
    max_length_scale: float = 5.0
    points_only_max_length_scale: float = 0.5
    init_length_scale: float = 0.5
    init_point_std: float = 0.01
    min_point_std: float = 1e-4
    min_normal_std: float = 1e-3
    min_value_noise: float = 1e-4
    pseudo_noise: float = 0.05
    fit_points: int = 48
    one_sided_max_length_scale: float | None = None
    one_sided_resultant: float = 0.35
    max_iterations: int = 60
    lr: float = 0.1
    rtol: float = 1e-4
    patience: int = 5
    objective: str = "marginal"

    def fit_config(self) -> FitConfig:
        """The :class:`~torch_gpis.gp.fit.FitConfig` of each fit."""
        return FitConfig(
            max_iterations=self.max_iterations,
            lr=self.lr,
            rtol=self.rtol,
            patience=self.patience,
            min_point_std=self.min_point_std,
            min_normal_std=self.min_normal_std,
            min_value_noise=self.min_value_noise,
            objective=self.objective,
        )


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
        history: Negative log marginal likelihood (summed over the batch) per Adam step, both
            fits one after the other.
        iterations: Adam steps of each fit (one or two entries; twice that for a batch whose
            members' normals are one-sided for some and all round for others, fitted both
            ways).
        converged: Whether each fit stopped on its tolerance rather than its step cap.
        free_used: `(..., K)` bool, the free points the posterior is conditioned on (those whose
            value it fell short of), or None without ``free_points``.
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
    iterations: list[int] = field(default_factory=list)
    converged: list[bool] = field(default_factory=list)
    free_used: torch.Tensor | None = None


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


def _check_free(free_points, free_mask, free_distance, points):
    """Validated free points `(..., K, d)`, their mask and distance bounds (inf: none)."""
    check_floating("free_points", free_points)
    check_min_dim("free_points", free_points, 2, "(..., K, d)")
    check_same_device_dtype("free_points", free_points, "points", points)
    batch, d = points.shape[:-2], points.shape[-1]
    if free_points.shape[-1] != d or free_points.shape[-2] < 1:
        shape = tuple(free_points.shape)
        raise ShapeError(f"`free_points` must have shape (..., K, {d}) with K >= 1, got {shape}")
    lead = batch + free_points.shape[-2:-1]
    free_points = broadcast_arg("free_points", free_points, lead + (d,))
    free_mask = check_mask("free_mask", free_mask, lead, free_points)
    if not bool(torch.isfinite(free_points).logical_or(~free_mask.unsqueeze(-1)).all()):
        raise InputDataError("`free_points` holds NaN or inf at unmasked entries")
    if free_distance is None:
        inf = torch.full(lead, torch.inf, dtype=points.dtype, device=points.device)
        return free_points, free_mask, inf
    check_floating("free_distance", free_distance)
    check_same_device_dtype("free_distance", free_distance, "points", points)
    free_distance = broadcast_arg("free_distance", free_distance, lead)
    if bool(((free_distance <= 0) | free_distance.isnan()).logical_and(free_mask).any()):
        raise InputDataError("`free_distance` must be > 0 (or inf: no bound) at unmasked entries")
    return free_points, free_mask, free_distance


def _subset(points, normals, mask, m: int):
    """Evenly spread ``m`` of each member's real observations (masked when it has fewer)."""
    order = true_first(mask)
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


def _std_arg(value, default: float, batch, opts) -> tuple[torch.Tensor, bool]:
    """A noise std broadcast to the batch and whether it is fitted (iff ``value`` is None)."""
    if value is None:
        return torch.full(batch, default, **opts), True
    t = torch.as_tensor(value, **opts)
    if not bool(torch.isfinite(t).all()) or bool((t <= 0).any()):
        raise InputDataError(f"noise standard deviations must be finite and > 0, got {value}")
    return torch.broadcast_to(t, batch).clone(), False


def estimate_shape(
    points: torch.Tensor,
    normals: torch.Tensor | None = None,
    *,
    mask: torch.Tensor | None = None,
    remedy: str = "ellipsoid",
    point_std: float | torch.Tensor | None = None,
    normal_std: float | torch.Tensor | None = 0.1,
    kernel_class: type[StationaryKernel] = SquaredExponential,
    fit_points: int | None = None,
    steps: int | None = None,
    lr: float | None = None,
    length_scale: float | None = None,
    config: EstimatorConfig | None = None,
    free_points: torch.Tensor | None = None,
    free_mask: torch.Tensor | None = None,
    free_distance: torch.Tensor | None = None,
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
        fit_points: Observations per member used for the marginal likelihood (default
            ``config.fit_points``).
        steps: Adam steps per fit at most (0 keeps the initial guess; default
            ``config.max_iterations``).
        lr: Adam learning rate on the raw parameters (default ``config.lr``).
        length_scale: Initial length scale relative to the points' RMS radius (default
            ``config.init_length_scale``).
        config: An :class:`EstimatorConfig` (the tuned constants).
        free_points: Points `(..., K, d)` a sensor saw through, so outside the object (a depth
            camera's rays in front of what they hit and past the silhouette), or None. After
            the fit, each is a value observation ``tanh(normal_scale * distance)`` with
            ``distance`` the smaller of its distance to the nearest real point and
            ``free_distance``, taken where the posterior falls short of it
            (:mod:`torch_gpis.gp.free_space`); they add up to ``K`` rows to the posterior and
            do not enter the hyperparameter fit.
        free_mask: `(..., K)` bool, True for real free points (padding False).
        free_distance: `(..., K)` what the sensor knows of the free points' distances to the
            surface besides the points, e.g. the distance to the nearest place its image leaves
            possible for the object (a lower bound; inf for nothing), or None.

    Returns:
        A :class:`ShapeFit`.
    """
    cfg = config or EstimatorConfig()
    fit_points = cfg.fit_points if fit_points is None else fit_points
    steps = cfg.max_iterations if steps is None else steps
    lr = cfg.lr if lr is None else lr
    length_scale = cfg.init_length_scale if length_scale is None else length_scale
    if remedy not in REMEDIES:
        raise ValueError(f"`remedy` must be one of {REMEDIES}, got {remedy!r}")
    if not isinstance(fit_points, int) or fit_points < 1:
        raise ValueError(f"`fit_points` must be a positive int, got {fit_points!r}")
    if not isinstance(steps, int) or steps < 0:
        raise ValueError(f"`steps` must be a non-negative int, got {steps!r}")
    mask = _check(points, normals, mask)
    used = None
    if free_points is not None:
        free = _check_free(free_points, free_mask, free_distance, points)
    elif free_mask is not None or free_distance is not None:
        raise InputDataError("`free_mask` and `free_distance` need `free_points`")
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

    # point_std is given in the caller's unit; the fit works relative to the RMS radius
    ps_given = None if point_std is None else torch.as_tensor(point_std, **opts) / scale
    ps0, fit_ps = _std_arg(ps_given, cfg.init_point_std, batch, opts)
    ns0, fit_ns = _std_arg(normal_std, 0.1, batch, opts)
    fit_cfg = FitConfig(**{**cfg.fit_config().__dict__, "max_iterations": steps, "lr": lr})

    def fit(kern: StationaryKernel, prior, ps, ns, min_slope=None) -> FitResult:
        return fit_hyperparameters(
            p_sub,
            n_sub,
            kernel=kern,
            prior_mean=prior,
            point_std=ps,
            normal_std=ns,
            learn_point_std=fit_ps,
            learn_normal_std=fit_ns,
            mask=m_sub,
            config=fit_cfg,
            min_slope=min_slope,
        )

    def fit_all(upper: float) -> tuple[list[FitResult], torch.Tensor | None]:
        """Both fits with ``l`` at most ``upper`` RMS radii; the ellipsoid's slope length."""
        bounds = Interval(cfg.min_length_scale, upper, log=True)
        # the start must lie inside the open interval: a start at a bound begins just inside it
        lo, hi = bounds.lower * (1 + 1e-6), bounds.upper * (1 - 1e-6)
        kernel = kernel_class(
            length_scale=min(max(float(length_scale), lo), hi),
            variance=1.0,
            length_scale_constraint=bounds,
            variance_constraint=Positive(log=True),
        )
        res = fit(kernel, 1.0, ps0, ns0)
        if remedy != "ellipsoid":
            return [res], None
        # Second fit: l, s2 and noise *with* the shaped mean, whose slope length is frozen at
        # the first fit's 1 / normal_scale (capped at the RMS radius: from points alone the
        # slope is not identified). Hyperparameters of the constant-bias model do not suit the
        # residual: from dense points only they are long and smooth, and a smooth GP fitted to
        # the ellipsoid's misfit extrapolates wildly (bunny, 200 points: similarity -3.5).
        # Left free, the frozen slope would run to the flat optimum f = 0.
        tau = torch.minimum(1.0 / res.normal_scale, torch.ones_like(res.normal_scale))
        prior = fit_ellipsoid(p_sub, m_sub, tau)
        # A given noise goes in as given, so the fitter adds its floor once (from points only,
        # where the floor is 2 % of the radius); a fitted one starts where the first fit ended.
        # With normals the floors (1e-4, 1e-3) are negligible and the first fit's value is
        # passed on as before: the episodes' camera GP stays bit for bit.
        ps = ps0 if normals is None and not fit_ps else res.point_std
        ns = ns0 if normals is None and not fit_ns else res.normal_std
        last = fit(res.kernel, prior, ps, ns, _prior_slope(tau, normals))
        return [res, last], tau

    # from points alone the likelihood prefers ever longer, smoother fits (nothing fixes the
    # slope), which overshoot beyond the points: bound l by half the object's RMS radius there;
    # normals from one side leave the long scale as unidentified (it runs to the bound), so
    # their members get a bound of their own (a batch of both kinds is fitted both ways)
    upper = cfg.max_length_scale if normals is not None else cfg.points_only_max_length_scale
    one = _one_sided(n, mask, cfg)
    fits, hyper = [], None
    for bound, members in ((upper, ~one), (cfg.one_sided_max_length_scale, one)):
        if bool(members.any()):
            run, tau = fit_all(bound)
            h = _hyper(run[-1], tau)
            hyper = h if hyper is None else _merge(members, hyper, h)
            fits += run

    with torch.no_grad():
        ls, s2, c, ps, ns, tau = (hyper[k] for k in ("ls", "s2", "c", "ps", "ns", "tau"))
        # the posterior in the caller's coordinates: every length times the RMS radius
        kern = kernel_class(length_scale=ls * scale, variance=s2, **hyper["unitless"])
        if remedy == "pseudo":
            post = _pseudo_posterior(x, n, mask, center, kern, c / scale, ps * scale, ns, cfg)
        else:
            prior = 1.0 if tau is None else fit_ellipsoid(x, mask, tau * scale)
            slope = None if tau is None else _prior_slope(tau * scale, normals)
            post = condition_tied(
                kern, prior, x, n, ps * scale, ns, cfg.min_value_noise, slope, mask=mask
            )
        if free_points is not None:
            post, used = _with_free_space(post, x, mask, c / scale, *free)
    return ShapeFit(
        posterior=post,
        length_scale=ls * scale,
        variance=s2,
        normal_scale=c / scale,
        point_std=ps * scale,
        normal_std=ns,
        center=center,
        scale=scale,
        history=[h for f in fits for h in f.history],
        iterations=[f.iterations for f in fits],
        converged=[f.converged for f in fits],
        free_used=used,
    )


def _prior_slope(tau: torch.Tensor, normals) -> torch.Tensor | None:
    """The ellipsoid's slope on its surface, ``1 / tau`` `(...)`, from points only; else None.

    From points only the slope ``c`` tied to the kernel is not identified and the ellipsoid's
    slope length is capped at the RMS radius, so the prior can be steeper than ``c``: a point's
    location noise then moves ``f`` by the prior's slope, and ``c`` would understate it (noisy
    points at density were interpolated as shape; docs/experiments.md). With normals the
    normals fix the slope, and the rule is left out (``tau`` is ``1 / c`` of the first fit
    unless that exceeds the RMS radius), so those fits, and the episodes' camera GP, stay as
    they were.
    """
    return 1.0 / tau if normals is None else None


def _one_sided(normals: torch.Tensor | None, mask: torch.Tensor, cfg) -> torch.Tensor:
    """Bool `(...)`: the members whose normals come from one side (none without normals).

    Over a closed surface the normals average to zero, so the mean of ``N`` normals drawn all
    round has a length of about ``1 / sqrt(N)``, below ``2.6 / sqrt(N)`` in 99 % of draws even
    when they all lie on one axis (a flat box); from one side it is about 0.5. A member is
    one-sided when the length exceeds both that and ``cfg.one_sided_resultant``; none is when
    ``cfg.one_sided_max_length_scale`` is None.
    """
    if normals is None or cfg.one_sided_max_length_scale is None:
        return torch.zeros(mask.shape[:-1], dtype=torch.bool, device=mask.device)
    w = mask.to(normals.dtype).unsqueeze(-1)
    count = w.sum(-2)
    length = ((normals * w).sum(-2) / count).norm(dim=-1)
    return length > torch.clamp(2.6 / count.squeeze(-1).sqrt(), min=cfg.one_sided_resultant)


def _hyper(res: FitResult, tau) -> dict:
    """The fitted values the posterior is built from (normalised units)."""
    return {"ls": res.length_scale, "s2": res.variance, "c": res.normal_scale,
            "ps": res.point_std, "ns": res.normal_std, "tau": tau,
            "unitless": res.kernel.scale_free_hyper()}  # fmt: skip


def _merge(pick: torch.Tensor, a: dict, b: dict) -> dict:
    """Per member ``b``'s values where ``pick`` `(...)` is True, else ``a``'s."""

    def where(u, v):
        return torch.where(pick, v, u)

    out = {k: where(a[k], b[k]) for k in ("ls", "s2", "c", "ps", "ns")}
    out["tau"] = None if a["tau"] is None else where(a["tau"], b["tau"])
    out["unitless"] = {k: where(v, b["unitless"][k]) for k, v in a["unitless"].items()}
    return out


def _with_free_space(post, x, mask, c_u, free, free_mask, bound):
    """``post`` conditioned on free space (:func:`~torch_gpis.gp.free_space.add_free_space`).

    ``c_u`` is the slope in the caller's unit `(...)`; ``bound`` the given distance bounds.
    """
    free = torch.where(free_mask.unsqueeze(-1), free, x[..., :1, :])  # padding: finite, inert
    dist = torch.minimum(nearest_distance(free, x, mask), bound)
    values = free_space_values(dist, c_u.unsqueeze(-1))
    return add_free_space(post, free, values, free_mask)


def _pseudo_posterior(x, n, mask, center, kernel, c_u, ps_u, ns, cfg) -> Posterior:
    """Constant bias plus inward off-surface points (along normals) and the centroid.

    ``c_u`` is the slope and ``ps_u`` the location noise in the caller's unit.
    """
    depth = 0.5 * kernel.length_scale.to(x.dtype)  # (...,): offset in the caller's unit
    opts = {"dtype": x.dtype, "device": x.device}
    zeros_n = torch.zeros(mask.shape, **opts)
    pts, vals, msk, nmask = [x], [zeros_n], [mask], [mask]
    noise = [((c_u * ps_u).square() + cfg.min_value_noise).unsqueeze(-1).expand(mask.shape)]
    nrm = [n] if n is not None else None
    if n is not None:
        pts.append(x - depth[..., None, None] * n)
        vals.append((-c_u * depth).unsqueeze(-1).expand(mask.shape))
        msk.append(mask)
        nmask.append(torch.zeros_like(mask))
        noise.append(torch.full(mask.shape, cfg.pseudo_noise, **opts))
        nrm.append(n)
    batch = mask.shape[:-1]
    pts.append(center.unsqueeze(-2))
    vals.append(torch.full(batch + (1,), -1.0, **opts))
    msk.append(torch.ones(batch + (1,), dtype=torch.bool, device=x.device))
    nmask.append(torch.zeros(batch + (1,), dtype=torch.bool, device=x.device))
    noise.append(torch.full(batch + (1,), cfg.pseudo_noise, **opts))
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
    return GPIS(kernel, 1.0).condition(
        torch.cat(pts, -2), None if nrm is None else torch.cat(nrm, -2), **kw
    )


#: The keywords :func:`fit_shape` gives :func:`estimate_shape` unless told otherwise, keyed by
#: whether normals are given. With normals, a long squared exponential plus a short Matérn 5/2
#: (:class:`TwoScaleMatern52`; a short squared exponential rounds creases and its share runs
#: to its bound at density), the long length scale at most one RMS radius (half of one when
#: the normals come from one side), and the likelihood on up to 96 observations (from one side
#: 96 fit clearly better than 48 or 64; with normals all around the count makes no
#: difference); from points only, Matérn 5/2 (a squared
#: exponential through dense surface points overshoots inside the object) and location noise of
#: at least 2 % of the RMS radius (surface points alone do not identify their noise, and a fit
#: that interpolates a sensor's noise as shape falls apart at density). Measured on the
#: benchmark's meshes (docs/experiments.md).
FIT_SHAPE_DEFAULTS: dict[bool, dict] = {
    True: {
        "kernel_class": TwoScaleMatern52,
        "config": EstimatorConfig(
            max_length_scale=1.0, fit_points=96, one_sided_max_length_scale=0.5
        ),
    },
    False: {"kernel_class": Matern52, "config": EstimatorConfig(min_point_std=0.02)},
}


def fit_shape(points: torch.Tensor, normals: torch.Tensor | None = None, **kwargs) -> Posterior:
    """Estimate a shape from surface points and optional normals in one call.

    Hyperparameters (length scale, signal variance, noise, and the gradient a unit normal
    implies) come from the marginal likelihood in normalised coordinates, so the answer is the
    same up to scale for objects in metres or in units; the interior is kept solid by a shaped
    prior mean (see the module docs and :func:`estimate_shape` for the keywords). Unless given,
    the kernel and the config are those of :data:`FIT_SHAPE_DEFAULTS` (a long squared
    exponential plus a short Matérn 5/2 with normals; Matérn 5/2 without, the points' noise at
    least 2 % of their RMS radius); ``estimate_shape`` alone keeps the single squared
    exponential. Give a sensor's noise as ``point_std`` (and ``normal_std``): surface points do
    not reveal their own noise.

    Args:
        points: Surface points `(..., N, d)`.
        normals: Outward unit normals `(..., N, d)` or None.
        **kwargs: Keywords of :func:`estimate_shape` (``mask``, ``remedy``, ``point_std``, ...).

    Returns:
        The :class:`~torch_gpis.gp.Posterior` (batch shape `(...)`), a potential in the points'
        coordinates.
    """
    defaults = FIT_SHAPE_DEFAULTS[normals is not None]
    return estimate_shape(points, normals, **{**defaults, **kwargs}).posterior


__all__ = [
    "FIT_SHAPE_DEFAULTS",
    "REMEDIES",
    "EstimatorConfig",
    "ShapeFit",
    "estimate_shape",
    "fit_shape",
    "mean_slope",
]
