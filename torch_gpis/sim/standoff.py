"""The potential the reach controller is driven on: a GP estimate in the parametric shapes' form.

The controller's weights and far-field blend (``ControllerConfig.far_field``) were set on the
parametric potentials ``1 - exp(-s / decay)`` (:mod:`torch_gpis.shapes.parametric`), ``s`` a
distance. A GP estimate ``f`` of slope ``c`` on its surface gives the distance estimate
``s = (f - c * standoff) / c`` beyond the standoff; the controller sees

    ``g = 1 - exp(-s / decay)``

so that its zero level lies ``standoff`` off the estimated surface and its slope there is
``1 / decay`` as on a parametric shape. A GP's distance estimate is good only within a few
length scales of its data: further out the posterior returns to its bounded prior mean and
``s`` to a constant of about a centimetre. Every point of the object lies within
``radius`` of ``center`` (a sphere around the seen and completed points), so
``|x - center| - radius`` is a lower bound of the distance that grows far away; the distance
used is the larger of the two, and the controller's far-field blend
(``ControllerConfig.far_field``) works as on a parametric shape.

Outside that sphere the GP's estimate may also *fall* with the distance: its mean overshoots
the bias past the data and comes back to it (derivative observations ring). Taking the larger
of the two there makes a trap: a ring where the falling GP estimate meets the rising bound, on
which the reach circles without converging. Outside the sphere, wherever the GP's estimate
falls outward (``grad s . u < 0``, ``u`` pointing away from the centre), the bound is used
instead; the descent then points inwards on both sides of the switch.
"""

from __future__ import annotations

import torch

from torch_gpis.potential import Potential
from torch_gpis.shapes.combinators import DerivedPotential

#: Decay length of the driven potential (metres), the parametric shapes' default.
DECAY = 0.1
#: Largest exponent argument (keeps ``exp`` finite deep inside an estimate).
_MAX_ARG = 30.0


class StandoffPotential(DerivedPotential):
    """``1 - exp(-(f - c * standoff) / (c * DECAY))`` of a base potential, per batch member.

    Args:
        base: The estimate, batch `(B,)`.
        slope: Its slope ``c`` on the surface `(B,)` (1 / metres).
        standoff: Standoffs `(B,)` (metres; negative inside the estimate).
        center: Centres `(B, 3)` of spheres holding the object.
        radius: Their radii `(B,)`.
    """

    def __init__(
        self,
        base: Potential,
        slope: torch.Tensor,
        standoff: torch.Tensor,
        center: torch.Tensor,
        radius: torch.Tensor,
    ) -> None:
        self.base = base
        self.center = center[:, None]
        self.radius = (radius + standoff)[:, None]
        self.level = (slope * standoff)[:, None]
        self.scale = (slope * DECAY)[:, None]

    def mean_grad_hess(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Value `(B, M)`, gradient `(B, M, d)`, Hessian `(B, M, d, d)`."""
        f, g, h = self.base.mean_grad_hess(x)
        c = self.scale / DECAY
        s = (f - self.level) / c  # the GP's distance estimate beyond the standoff
        ds, hs = g / c[..., None], h / c[..., None, None]
        r = x - self.center
        rn = r.norm(dim=-1).clamp_min(1e-9)
        far = rn - self.radius  # lower bound of the distance beyond the standoff
        u = r / rn[..., None]
        falling = (far > 0) & ((ds * u).sum(-1) < 0)  # the GP's ringing past its data
        use = (far > s) | falling
        if bool(use.any()):
            eye = torch.eye(x.shape[-1], dtype=x.dtype, device=x.device)
            hf = (eye - u[..., :, None] * u[..., None, :]) / rn[..., None, None]
            s = torch.where(use, far, s)
            ds = torch.where(use[..., None], u, ds)
            hs = torch.where(use[..., None, None], hf, hs)
        e = torch.exp((-s / DECAY).clamp(max=_MAX_ARG))
        k = e / DECAY  # dg/ds
        gg = k[..., None] * ds
        hh = k[..., None, None] * (hs - ds[..., :, None] * ds[..., None, :] / DECAY)
        return 1.0 - e, gg, hh
