"""The hyperparameter fitter: maximise the GPIS marginal likelihood, batched (docs/model.md).

Every batch member gets its own length scale ``l``, signal variance ``s2`` and noise; the loss
is the sum of the members' negative log marginal likelihoods, so they do not interact. The
model ties the noise and the slope to the kernel:

- **the slope a unit normal implies** is ``normal_scale = c = m_d sqrt(s2) / l`` with
  ``m_d = E|N(0, I_d)|`` (:func:`mean_slope`), the prior's mean gradient norm on its zero
  set, so slope, length scale and bias agree by construction. Left free, the likelihood drives
  the slope to 0 (a zero gradient matches the prior mean of the gradient best);
- the normals are *unit* vectors read as gradients ``c n``, so their density carries the
  Jacobian ``c^(d N_n)`` of that reading, added to the likelihood; without it the fit again
  prefers ``c -> 0`` and a length scale at its upper bound;
- a point's location noise ``point_std`` (length unit) moves ``f`` by about ``c`` times it:
  value-noise variance ``(c point_std)^2`` plus a floor in units of ``f`` (without the floor a
  vanishing slope would make the values noise-free and a very long length scale fit them);
- ``normal_std`` is the noise per component of a unit normal: gradient-noise variance
  ``(c normal_std)^2``.

Every parameter is unconstrained underneath and mapped smoothly (the kernel's constraints,
:mod:`torch_gpis.gp.constraints`; the noise as ``sqrt(exp(2 raw) + floor^2)``), so no bound
has a zero gradient. Adam runs until the loss changes by less than ``rtol`` (relative) for
``patience`` steps in a row, or ``max_iterations`` steps. ``FitConfig(objective="loo")`` puts
the leave-one-out log predictive density of the observations in place of the marginal
likelihood (the Jacobian kept).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import nn

from torch_gpis._validation import (
    as_tensor,
    broadcast_arg,
    check_floating,
    check_mask,
    check_min_dim,
    check_normals,
)
from torch_gpis.errors import ArgumentTypeError, InputDataError, ShapeError
from torch_gpis.gp.constraints import Positive
from torch_gpis.gp.gpis import GPIS, Posterior
from torch_gpis.gp.kernels import SquaredExponential, StationaryKernel
from torch_gpis.potential import Potential

#: The fitter's objectives: the log marginal likelihood, or the leave-one-out log predictive
#: density of the observations (:meth:`~torch_gpis.gp.gpis.Posterior.loo_log_predictive`).
OBJECTIVES = ("marginal", "loo")


def mean_slope(d: int) -> float:
    """``E|g|`` for ``g ~ N(0, I_d)``: the mean gradient norm of a unit-variance, unit-length GP.

    The prior's gradient is ``N(0, s2 / l^2 I)`` and independent of its value, so a surface of
    ``GP(1, s2, l)`` has a slope of ``sqrt(s2) / l`` times this on average: the gradient a unit
    normal implies.
    """
    return math.sqrt(2.0) * math.exp(math.lgamma((d + 1) / 2) - math.lgamma(d / 2))


def normal_scale(kernel: StationaryKernel, d: int) -> torch.Tensor:
    """The slope a unit normal implies, ``m_d sqrt(s2) / l``, `batch_shape` (1 / length unit).

    ``l`` is the kernel's :meth:`~torch_gpis.gp.kernels.StationaryKernel.slope_length`: the
    length scale for a single-scale kernel.
    """
    return mean_slope(d) * kernel.variance.sqrt() / kernel.slope_length()


@dataclass(frozen=True)
class FitConfig:
    """Settings of :func:`fit_hyperparameters`; every field says why it has its default.

    Attributes:
        max_iterations: Cap on Adam steps, a safety net: fits of tens to hundreds of
            observations settle (``rtol``) within 30-150 steps.
        lr: Adam step on the raw parameters; on log-scale constraints 0.1 is a 10 % change.
        rtol: Converged when the loss changes by less than this, relative to ``max(|loss|, 1)``.
        patience: Steps in a row below ``rtol``: Adam's loss can pause for a step and move on.
        min_point_std: Floor of the location noise (points' unit), keeps the Gram matrix
            well posed when points nearly coincide.
        min_normal_std: Floor of the noise per normal component, same reason.
        min_value_noise: Floor of the value-noise variance in units of ``f`` (the bias is 1):
            without it a vanishing slope would make the values exact (see the module docs).
        objective: ``"marginal"``, the log marginal likelihood, or ``"loo"``, the sum of the
            leave-one-out log predictive densities of the rows (``O(n^3)`` per step for the
            inverse; both with the normals' Jacobian).
    """

    max_iterations: int = 200
    lr: float = 0.1
    rtol: float = 1e-4
    patience: int = 5
    min_point_std: float = 1e-4
    min_normal_std: float = 1e-3
    min_value_noise: float = 1e-4
    objective: str = "marginal"

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise InputDataError(f"`objective` must be one of {OBJECTIVES}, got {self.objective!r}")
        if not isinstance(self.max_iterations, int) or self.max_iterations < 0:
            raise InputDataError(f"`max_iterations` must be an int >= 0, got {self.max_iterations}")
        if not isinstance(self.patience, int) or self.patience < 1:
            raise InputDataError(f"`patience` must be an int >= 1, got {self.patience}")
        for name in ("lr", "rtol", "min_point_std", "min_normal_std", "min_value_noise"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise InputDataError(f"`{name}` must be finite and > 0, got {v}")


@dataclass
class FitResult:
    """What :func:`fit_hyperparameters` returns (all tensors `batch_shape`, detached).

    Attributes:
        posterior: The posterior conditioned with the fitted hyperparameters.
        kernel: The fitted kernel (its constraints kept, parameters frozen).
        length_scale: Fitted length scale.
        variance: Fitted signal variance.
        normal_scale: The slope a unit normal implies, ``m_d sqrt(s2) / l``.
        point_std: Location noise of the points (fitted or the fixed value).
        normal_std: Noise per normal component (fitted or the fixed value).
        point_noise: The value-noise variance these imply, ``(c point_std)^2 + floor``.
        normal_noise: The gradient-noise variance, ``(c normal_std)^2``.
        history: Loss (negative log likelihood summed over the batch) per step.
        iterations: Adam steps taken.
        converged: Whether the tolerance stopped the fit (False: the iteration cap did).
    """

    posterior: Posterior
    kernel: StationaryKernel
    length_scale: torch.Tensor
    variance: torch.Tensor
    normal_scale: torch.Tensor
    point_std: torch.Tensor
    normal_std: torch.Tensor
    point_noise: torch.Tensor
    normal_noise: torch.Tensor
    history: list[float] = field(default_factory=list)
    iterations: int = 0
    converged: bool = False


def _std(raw: torch.Tensor, floor: float) -> torch.Tensor:
    """A noise standard deviation from its raw log: ``sqrt(exp(2 raw) + floor^2)`` (smooth)."""
    return (raw.exp().square() + floor**2).sqrt()


def value_slope(c: torch.Tensor, min_slope: torch.Tensor | None) -> torch.Tensor:
    """The slope `(...)` that turns a point's location noise into value noise.

    It is the tied slope ``c``, or ``min_slope`` where that is larger (None: ``c``). A point
    off the surface by ``delta`` along the normal has ``f`` about ``|grad f| delta``.
    With a shaped prior mean steeper than the kernel's slope (the points-only ellipsoid, whose
    slope is not tied to ``c``), ``|grad f|`` is the prior's, and ``c`` would understate the
    noise.
    """
    return c if min_slope is None else torch.maximum(c, min_slope.to(c))


def condition_tied(
    kernel: StationaryKernel,
    prior_mean,
    points: torch.Tensor,
    normals: torch.Tensor | None,
    point_std: torch.Tensor,
    normal_std: torch.Tensor,
    min_value_noise: float = FitConfig.min_value_noise,
    min_slope: torch.Tensor | None = None,
    **condition_kwargs,
) -> Posterior:
    """Condition with the noise and slope tied to the kernel as the fitter models them.

    Args:
        kernel: The kernel (length scale in the points' unit).
        prior_mean: Bias, `batch_shape` tensor or Potential.
        points: `(..., N, d)`.
        normals: `(..., N, d)` unit normals or None.
        point_std: Location noise `(...)` in the points' unit.
        normal_std: Noise per normal component `(...)`.
        min_value_noise: Floor of the value-noise variance (units of ``f``).
        min_slope: `(...)` or None: the slope that turns location noise into value noise is
            at least this (1 / length unit), e.g. a shaped prior mean's slope at its surface
            where it is steeper than the kernel's tied slope (see :func:`value_slope`).
        **condition_kwargs: ``mask``, ``normal_mask``, ``values`` of :meth:`GPIS.condition`.

    Returns:
        The :class:`Posterior`.
    """
    c = normal_scale(kernel, points.shape[-1]).to(points.dtype)
    cv = value_slope(c, min_slope)
    kw = {
        "point_noise": ((cv * point_std).square() + min_value_noise).unsqueeze(-1),
        "normal_scale": c,
        **condition_kwargs,
    }
    if normals is not None:
        kw["normal_noise"] = (c * normal_std).square().unsqueeze(-1)
    return GPIS(kernel, prior_mean).condition(points, normals, **kw)


def fit_hyperparameters(
    points: torch.Tensor,
    normals: torch.Tensor | None = None,
    *,
    kernel: StationaryKernel | None = None,
    prior_mean: float | torch.Tensor | Potential = 1.0,
    point_std: float | torch.Tensor = 0.01,
    normal_std: float | torch.Tensor = 0.1,
    learn_point_std: bool = True,
    learn_normal_std: bool = True,
    mask: torch.Tensor | None = None,
    normal_mask: torch.Tensor | None = None,
    values: torch.Tensor | None = None,
    config: FitConfig | None = None,
    min_slope: torch.Tensor | None = None,
) -> FitResult:
    """Fit the kernel's length scale and variance (and the noise) by maximum likelihood.

    Args:
        points: `(..., N, d)` observation sites.
        normals: `(..., N, d)` unit normals or None.
        kernel: Initial kernel: its class, starting values and constraints (copied, never
            modified); every hyperparameter it has is fitted. Default
            ``SquaredExponential(1, 1)`` with log-scale ``Positive`` constraints (scale-free
            steps).
        prior_mean: Fixed prior mean: the bias, a `batch_shape` tensor or a shaped mean.
        point_std: Location noise `(...)` in the points' unit: the start, or the fixed value
            with ``learn_point_std=False`` (either way combined with the floor as
            ``sqrt(point_std^2 + min_point_std^2)``).
        normal_std: Noise per normal component `(...)`: the start or the fixed value (with
            its floor likewise).
        learn_point_std: Fit ``point_std``.
        learn_normal_std: Fit ``normal_std`` (ignored without normals).
        mask: `(..., N)` bool, True for real observations.
        normal_mask: `(..., N)` bool, True where the normal is observed.
        values: Observed values `(..., N)` (default 0: surface points).
        config: A :class:`FitConfig`.
        min_slope: `(...)` lower bound of the slope that turns location noise into value noise
            (:func:`value_slope`), or None for the tied slope.

    Returns:
        A :class:`FitResult`.
    """
    cfg = config or FitConfig()
    check_floating("points", points)
    check_min_dim("points", points, 2, "(..., N, d)")
    if points.shape[-2] == 0:
        raise ShapeError("`points` is empty: give at least one observation (N >= 1)")
    if normals is not None:
        check_normals(normals, points)
    if kernel is None:
        kernel = SquaredExponential(
            1.0,
            1.0,
            length_scale_constraint=Positive(log=True),
            variance_constraint=Positive(log=True),
        )
    if not isinstance(kernel, StationaryKernel):
        raise ArgumentTypeError(f"`kernel` must be a StationaryKernel, got {type(kernel)!r}")
    opts = {"dtype": points.dtype, "device": points.device}
    d = points.shape[-1]
    batch = torch.broadcast_shapes(points.shape[:-2], kernel.batch_shape)
    mask_t = check_mask("mask", mask, points.shape[:-1], points)

    kern = kernel.copy_to(**opts)
    names = [k for k in (*kern._parameters, *kern._buffers) if k.startswith("raw_")]
    for name in names:  # one learnable value per member
        raw = getattr(kern, name).detach().expand(batch).clone()
        kern._buffers.pop(name, None)
        kern.register_parameter(name, nn.Parameter(raw))
    raw_ps = _raw_std("point_std", point_std, batch, opts)
    raw_ns = _raw_std("normal_std", normal_std, batch, opts)
    free = list(kern.parameters())
    for raw, learn in (
        (raw_ps, learn_point_std),
        (raw_ns, learn_normal_std and normals is not None),
    ):
        if learn:
            free.append(raw.requires_grad_(True))

    n_grad = 0.0
    if normals is not None:  # the Jacobian of reading unit normals as gradients c n
        nm = check_mask("normal_mask", normal_mask, points.shape[:-1], points) & mask_t
        n_grad = d * nm.to(points.dtype).sum(-1)
    kw = {"mask": mask, "normal_mask": normal_mask, "values": values}

    def loss_of() -> torch.Tensor:
        post = condition_tied(
            kern,
            prior_mean,
            points,
            normals,
            _std(raw_ps, cfg.min_point_std),
            _std(raw_ns, cfg.min_normal_std),
            cfg.min_value_noise,
            min_slope,
            **kw,
        )
        c = normal_scale(kern, d)
        if cfg.objective == "loo":
            fit = post.loo_log_predictive()
        else:
            fit = post.log_marginal_likelihood()
        return -(fit + n_grad * c.log()).sum()

    history: list[float] = []
    converged, calm = False, 0
    opt = torch.optim.Adam(free, lr=cfg.lr)
    for _ in range(cfg.max_iterations):
        opt.zero_grad()
        loss = loss_of()
        if not bool(torch.isfinite(loss)):
            raise InputDataError("the marginal likelihood is not finite; check the data's scale")
        loss.backward()
        opt.step()
        history.append(float(loss.detach()))
        if len(history) > 1:
            change = abs(history[-1] - history[-2]) / max(abs(history[-1]), 1.0)
            calm = calm + 1 if change < cfg.rtol else 0
            if calm >= cfg.patience:
                converged = True
                break

    kern.requires_grad_(False).zero_grad(set_to_none=True)
    with torch.no_grad():
        ps, ns = _std(raw_ps, cfg.min_point_std), _std(raw_ns, cfg.min_normal_std)
        post = condition_tied(
            kern, prior_mean, points, normals, ps, ns, cfg.min_value_noise, min_slope, **kw
        )
        c = normal_scale(kern, d)
    return FitResult(
        posterior=post,
        kernel=kern,
        length_scale=kern.length_scale.detach(),
        variance=kern.variance.detach(),
        normal_scale=c,
        point_std=ps.detach(),
        normal_std=ns.detach(),
        point_noise=((value_slope(c, min_slope) * ps).square() + cfg.min_value_noise).detach(),
        normal_noise=(c * ns).square().detach(),
        history=history,
        iterations=len(history),
        converged=converged,
    )


def _raw_std(name: str, value, batch, opts) -> torch.Tensor:
    """The raw log of a noise std; the effective std is ``sqrt(value^2 + floor^2)``."""
    t = as_tensor(name, value, torch.empty((), **opts))
    if not bool(torch.isfinite(t).all()) or bool((t <= 0).any()):
        raise InputDataError(f"`{name}` must be finite and > 0, got {value}")
    return broadcast_arg(name, t, batch).log().detach().clone()


__all__ = [
    "FitConfig",
    "FitResult",
    "condition_tied",
    "fit_hyperparameters",
    "mean_slope",
    "normal_scale",
    "value_slope",
]
