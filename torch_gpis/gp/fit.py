"""Hyperparameter fitting by maximising the log marginal likelihood, batched."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from torch_gpis._validation import check_positive
from torch_gpis.gp.gpis import GPIS, Posterior
from torch_gpis.gp.kernels import SquaredExponential, StationaryKernel
from torch_gpis.potential import Potential


@dataclass
class FitResult:
    """What :func:`fit_hyperparameters` returns.

    Attributes:
        posterior: The posterior conditioned with the fitted hyperparameters (detached).
        length_scale: Fitted length scale, `batch_shape`.
        variance: Fitted signal variance, `batch_shape`.
        point_noise: Fitted value-noise variance, `batch_shape`.
        normal_noise: Fitted gradient-noise variance, `batch_shape` (or the fixed value).
        history: Negative log marginal likelihood (summed over the batch) per step.
    """

    posterior: Posterior
    length_scale: torch.Tensor
    variance: torch.Tensor
    point_noise: torch.Tensor
    normal_noise: torch.Tensor
    history: list[float] = field(default_factory=list)


def fit_hyperparameters(
    points: torch.Tensor,
    normals: torch.Tensor | None = None,
    *,
    kernel_class: type[StationaryKernel] = SquaredExponential,
    prior_mean: float | torch.Tensor | Potential = 1.0,
    length_scale: float = 1.0,
    variance: float = 1.0,
    point_noise: float = 1e-3,
    normal_noise: float = 1e-2,
    fit_noise: bool = True,
    min_noise: float = 1e-6,
    steps: int = 150,
    lr: float = 0.05,
    **condition_kwargs,
) -> FitResult:
    """Fit length scale, signal variance and noise by maximising the marginal likelihood.

    Each batch member gets its own hyperparameters (shape `(...)` of the points' batch); the
    loss is the sum of the members' negative log marginal likelihoods, so members do not
    interact. Parameters are optimised in log space with Adam, noise floored at ``min_noise``.

    Args:
        points: `(..., N, d)` observation sites.
        normals: `(..., N, d)` unit normals or None.
        kernel_class: Kernel to fit (a :class:`StationaryKernel` subclass).
        prior_mean: Fixed prior mean: the bias, or a shaped mean (a Potential).
        length_scale: Initial length scale.
        variance: Initial signal variance.
        point_noise: Initial (or fixed, with ``fit_noise=False``) value-noise variance.
        normal_noise: Initial (or fixed) gradient-noise variance.
        fit_noise: Whether the noise variances are fitted too.
        min_noise: Lower bound added to fitted noise variances, keeps the Gram matrix well posed.
        steps: Adam iterations.
        lr: Adam learning rate (in log space).
        **condition_kwargs: Passed to :meth:`GPIS.condition` (``mask``, ``values``, ...).

    Returns:
        A :class:`FitResult`.
    """
    for name, v in (
        ("length_scale", length_scale),
        ("variance", variance),
        ("point_noise", point_noise),
        ("normal_noise", normal_noise),
        ("lr", lr),
    ):
        check_positive(name, v)
    if steps < 0:
        raise ValueError(f"`steps` must be >= 0, got {steps}")
    batch = points.shape[:-2]
    opts = {"device": points.device, "dtype": points.dtype}

    def log_param(v: float) -> torch.Tensor:
        return torch.full(batch, float(v), **opts).log().requires_grad_(True)

    raw = {"ls": log_param(length_scale), "s2": log_param(variance)}
    if fit_noise:
        raw["pn"] = log_param(point_noise)
        if normals is not None:
            raw["nn"] = log_param(normal_noise)
    opt = torch.optim.Adam(list(raw.values()), lr=lr)

    def build(params: dict[str, torch.Tensor]) -> Posterior:
        kern = kernel_class(length_scale=params["ls"].exp(), variance=params["s2"].exp())
        pn = params["pn"].exp() + min_noise if "pn" in params else point_noise
        nn = params["nn"].exp() + min_noise if "nn" in params else normal_noise
        pn_ = pn.unsqueeze(-1) if torch.is_tensor(pn) else pn
        nn_ = nn.unsqueeze(-1) if torch.is_tensor(nn) else nn
        return GPIS(kern, prior_mean).condition(
            points, normals, point_noise=pn_, normal_noise=nn_, **condition_kwargs
        )

    history = []
    for _ in range(steps):
        opt.zero_grad()
        loss = -build(raw).log_marginal_likelihood().sum()
        loss.backward()
        opt.step()
        history.append(float(loss.detach()))
    with torch.no_grad():
        final = {k: v.detach() for k, v in raw.items()}
        post = build(final)

    def value(key: str, default: float) -> torch.Tensor:
        if key in final:
            return final[key].exp() + (min_noise if key in ("pn", "nn") else 0.0)
        return torch.full(batch, float(default), **opts)

    return FitResult(
        posterior=post,
        length_scale=final["ls"].exp(),
        variance=final["s2"].exp(),
        point_noise=value("pn", point_noise),
        normal_noise=value("nn", normal_noise),
        history=history,
    )
