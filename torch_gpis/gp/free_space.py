"""Free space as value observations: what a depth sensor saw through lies outside the object.

A depth camera sees through the space in front of every surface point it hits and past the
object's silhouette. Such a point is outside. Its distance to the surface is at most its
distance to the nearest observed surface point, and at least its distance to the nearest place
the image leaves possible for the object (hidden behind what it hit, or on it); the smaller of
the two is used, so a free point never claims more room than the image proves. The GP takes the
point as the value ``tanh(c * distance)``, the bounded form of the prior mean (``c * distance``
near the surface, with ``c`` the slope a unit normal implies; the bias 1 far away), with a
relative noise :data:`FREE_NOISE`: the distance is a bound, not a measurement.

A free point only says ``f > 0`` there; the value is the size of that claim. Where the
posterior already puts ``f`` above it, conditioning on the value would pull the potential
*down*, and the kernel carries that pull inwards: seen from one side, conservative values in
front of a compact object (the bunny) deepen the inside behind the seen half (hidden false
volume doubled). :func:`add_free_space` therefore conditions only on the free points whose value
the posterior falls short of: an active-set approximation of the inequality, as virtual
observations are added where a constraint is violated (Riihimaeki and Vehtari, "Gaussian
processes with monotonicity information", 2010).

Used by :func:`~torch_gpis.gp.estimator.estimate_shape` (``free_points``); the simulator's camera
GP takes the values and noise.
"""

from __future__ import annotations

import torch

from torch_gpis._masks import true_first
from torch_gpis.gp.gpis import Posterior

#: Relative noise (std / value) of a free-space value observation.
FREE_NOISE = 0.3
#: Floor of its noise variance (units of ``f``): keeps a free point next to the surface, whose
#: value is near 0, from pinning the potential there.
FREE_NOISE_FLOOR = 1e-4


def free_space_values(distance: torch.Tensor, normal_scale) -> torch.Tensor:
    """The value ``tanh(normal_scale * distance)`` of free points `(...)` at ``distance``.

    Args:
        distance: Estimates `(..., K)` of the points' distances to the surface.
        normal_scale: The slope on the surface (float or a tensor broadcasting to `(..., 1)`).
    """
    return torch.tanh(normal_scale * distance)


def free_space_noise(values: torch.Tensor) -> torch.Tensor:
    """Value-noise variance `(..., K)` of free-space observations of ``values`` `(..., K)`."""
    return (FREE_NOISE * values).square() + FREE_NOISE_FLOOR


def nearest_distance(
    points: torch.Tensor,
    sites: torch.Tensor,
    mask: torch.Tensor | None = None,
    block: int = 2048,
) -> torch.Tensor:
    """Distance `(..., K)` from each of ``points`` `(..., K, d)` to the nearest of ``sites``.

    ``sites`` is `(..., N, d)`; ``mask`` `(..., N)` marks the real ones (padding is never
    nearest). The pairwise distances are formed in blocks of ``block`` points, so memory stays
    ``O(block * N)`` per batch member.
    """
    out = []
    for i in range(0, points.shape[-2], block):
        dist = torch.cdist(points[..., i : i + block, :], sites)
        if mask is not None:
            dist = dist.masked_fill(~mask.unsqueeze(-2), torch.inf)
        out.append(dist.min(-1).values)
    return torch.cat(out, -1)


def add_free_space(
    posterior: Posterior,
    points: torch.Tensor,
    values: torch.Tensor,
    mask: torch.Tensor | None = None,
) -> tuple[Posterior, torch.Tensor]:
    """Condition ``posterior`` on the free points whose ``values`` its mean falls short of.

    One :meth:`~torch_gpis.gp.gpis.Posterior.update` with :func:`free_space_noise`. Raising the
    potential there does not push it below the value at the others: a second pass over the
    rest added no point on the benchmark's one-sided views (bunny, duck and a thin rod at 200
    points), so there is none.

    Args:
        posterior: The posterior on the surface observations (batch shape `(...)`).
        points: Free points `(..., K, d)`.
        values: Their values `(..., K)` (:func:`free_space_values`).
        mask: `(..., K)` bool, True for real points; default all.

    Returns:
        The updated posterior (``posterior`` itself when no point falls short) and `(..., K)`
        bool, True for the points it was conditioned on.
    """
    short = posterior.mean(points) < values
    if mask is not None:
        short = short & mask
    m = int(short.sum(-1).max()) if short.numel() else 0
    if m == 0:
        return posterior, short
    # those points first, padded to the largest count of the batch (the padding masked)
    order = true_first(short)[..., :m]
    pts = torch.gather(points, -2, order.unsqueeze(-1).expand(order.shape + points.shape[-1:]))
    val = torch.gather(values, -1, order)
    post = posterior.update(
        pts,
        None,
        point_noise=free_space_noise(val),
        mask=torch.gather(short, -1, order),
        values=val,
    )
    return post, short


__all__ = [
    "FREE_NOISE",
    "FREE_NOISE_FLOOR",
    "add_free_space",
    "free_space_noise",
    "free_space_values",
    "nearest_distance",
]
