"""Shared test helpers: tolerance table, seeded generators, derivative references."""

from __future__ import annotations

import torch

# One table of tolerances per dtype (float32 checks are looser by design, see the docs).
TOL = {
    torch.float64: {"atol": 1e-9, "rtol": 1e-7},
    torch.float32: {"atol": 1e-4, "rtol": 1e-4},
}

DTYPES = (torch.float64, torch.float32)
BATCH_SHAPES = ((), (2,), (2, 3))


def gen(seed: int = 0) -> torch.Generator:
    """A seeded CPU generator so every test is reproducible."""
    return torch.Generator().manual_seed(seed)


def randn(*shape, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    """Seeded standard normal tensor."""
    return torch.randn(*shape, generator=gen(seed), dtype=dtype)


def autograd_grad_hess(fn, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Value, gradient and Hessian of a pointwise scalar field by autograd.

    ``fn`` maps `(..., M, d)` to `(..., M)` and must act independently on each point, so the
    gradient of ``fn(x).sum()`` is the per-point gradient.

    Returns:
        ``f`` `(..., M)`, ``g`` `(..., M, d)`, ``H`` `(..., M, d, d)`.
    """
    x = x.detach().clone().requires_grad_(True)
    f = fn(x)
    (g,) = torch.autograd.grad(f.sum(), x, create_graph=True)
    rows = []
    for a in range(x.shape[-1]):
        (h,) = torch.autograd.grad(g[..., a].sum(), x, retain_graph=True)
        rows.append(h)
    return f.detach(), g.detach(), torch.stack(rows, dim=-2)
