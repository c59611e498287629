"""StandoffPotential: its level set, its far field and its derivatives against autograd."""

from __future__ import annotations

import torch

from torch_gpis.shapes import Sphere
from torch_gpis.sim.standoff import DECAY, StandoffPotential

D = torch.float64


class _Linear:
    """A steep, non-saturating potential ``c (|x - p| - r)`` (a GP near its data), batch (2,)."""

    dim = 3

    def __init__(self, c, p, r):
        self.c, self.p, self.r = c, p, r

    def mean_grad_hess(self, x):
        d = x - self.p[:, None]
        n = d.norm(dim=-1)
        u = d / n[..., None]
        eye = torch.eye(3, dtype=x.dtype)
        h = (
            self.c[:, None, None, None]
            * (eye - u[..., :, None] * u[..., None, :])
            / n[..., None, None]
        )
        return self.c[:, None] * (n - self.r[:, None]), self.c[:, None, None] * u, h


def _pot():
    c = torch.tensor([25.0, 8.0], dtype=D)
    p = torch.tensor([[0.5, 0.0, 0.04], [0.6, 0.1, 0.05]], dtype=D)
    r = torch.tensor([0.04, 0.03], dtype=D)
    base = _Linear(c, p, r)
    pot = StandoffPotential(base, c, torch.tensor([0.02, 0.01], dtype=D), p, r + 0.01)
    return base, pot, p, r


def test_zero_level_lies_the_standoff_off_and_the_slope_is_the_parametric_one():
    _, pot, p, r = _pot()
    x = (p + torch.stack([r + torch.tensor([0.02, 0.01], dtype=D), 0 * r, 0 * r], -1))[:, None]
    f, g, _ = pot.mean_grad_hess(x)
    torch.testing.assert_close(f, torch.zeros(2, 1, dtype=D), atol=1e-12, rtol=0)
    torch.testing.assert_close(g.norm(dim=-1), torch.full((2, 1), 1 / DECAY, dtype=D))
    # Far away it tends to 1 from below, like 1 - exp(-s / decay) of a sphere.
    far = pot.mean(p[:, None] + torch.tensor([[[1.0, 0.0, 0.0]]], dtype=D))
    assert bool(((far > 0.99) & (far < 1.0)).all())


def test_derivatives_match_autograd_near_and_in_the_far_field():
    base = Sphere(torch.tensor([[0.5, 0.0, 0.04], [0.6, 0.1, 0.05]], dtype=D), 0.04)
    c = torch.tensor([10.0, 10.0], dtype=D)
    # The sphere potential saturates at 1, so the bounding-sphere bound takes over far out.
    pot = StandoffPotential(base, c, torch.tensor([0.02, -0.01], dtype=D), base.center,
                            torch.tensor([0.05, 0.05], dtype=D))  # fmt: skip
    x = base.center[:, None] + torch.tensor(
        [[0.05, 0.01, 0.0], [0.0, 0.03, 0.02], [0.4, 0.1, 0.2]], dtype=D
    )
    f, g, h = pot.mean_grad_hess(x)
    for b in range(2):
        for m in range(3):
            xi = x[b, m].clone().requires_grad_(True)

            def fn(y, b=b):
                out = torch.zeros(2, 1, 3, dtype=D)
                out[b, 0] = y
                return pot.mean_grad_hess(out)[0][b, 0]

            ga = torch.autograd.functional.jacobian(fn, xi)
            ha = torch.autograd.functional.hessian(fn, xi)
            torch.testing.assert_close(g[b, m], ga, atol=1e-9, rtol=1e-7)
            torch.testing.assert_close(h[b, m], ha, atol=1e-8, rtol=1e-6)
