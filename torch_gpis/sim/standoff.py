"""The potential the reach controller is driven on: a GP estimate in the parametric shapes' form.

The controller's weights and far-field blend (``ControllerConfig.far_field``) were set on the
parametric potentials ``1 - exp(-s / decay)`` (:mod:`torch_gpis.shapes.parametric`), ``s`` a
distance. A GP estimate ``f`` of slope ``c`` on its surface gives the distance estimate
``s = (f - c * standoff) / c`` beyond the standoff; the controller sees

    ``g = 1 - exp(-s / decay)``

so that its zero level lies ``standoff`` off the estimated surface, its slope there is
``1 / decay`` as on a parametric shape, and far from the object it tends to 1 whatever the GP
does there (a GP with a steep fitted slope grows without bound away from its data).
"""

from __future__ import annotations

import torch

from torch_gpis.potential import Potential

#: Decay length of the driven potential (metres), the parametric shapes' default.
DECAY = 0.1
#: Largest exponent argument (keeps ``exp`` finite deep inside an estimate).
_MAX_ARG = 30.0


class StandoffPotential(Potential):
    """``1 - exp(-(f - c * standoff) / (c * DECAY))`` of a base potential, per batch member.

    Args:
        base: The estimate, batch `(B,)`.
        slope: Its slope ``c`` on the surface `(B,)` (1 / metres).
        standoff: Standoffs `(B,)` (metres; negative inside the estimate).
    """

    def __init__(self, base: Potential, slope: torch.Tensor, standoff: torch.Tensor) -> None:
        self.base = base
        self.level = (slope * standoff)[:, None]
        self.scale = (slope * DECAY)[:, None]
        self.dim = base.dim

    def mean_grad_hess(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Value `(B, M)`, gradient `(B, M, d)`, Hessian `(B, M, d, d)`."""
        f, g, h = self.base.mean_grad_hess(x)
        e = torch.exp((-(f - self.level) / self.scale).clamp(max=_MAX_ARG))
        k = e / self.scale  # dg/df
        gg = k[..., None] * g
        hh = k[..., None, None] * (
            h - g[..., :, None] * g[..., None, :] / self.scale[..., None, None]
        )
        return 1.0 - e, gg, hh

    @property
    def batch_shape(self) -> torch.Size:
        """The base potential's batch shape."""
        return self.base.batch_shape
