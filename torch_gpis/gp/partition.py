"""A regular grid of overlapping cells and its smooth partition of unity (for local GP experts).

Space is tiled by cubes of side ``c`` (cell ``j`` spans ``[j c, (j + 1) c)`` on every axis, the
origin fixed at 0 so that all objects and all updates share one grid). Each cell carries a weight

``w_j(x) = prod_a W(x_a)``, with the 1-D weight ramping across each face of the cell over
``[face - b, face + b]`` by the quintic smoothstep ``S(t) = 10 t^3 - 15 t^4 + 6 t^5``.

``S`` is C2 (``S'`` and ``S''`` vanish at both ends) and ``S(t) + S(1 - t) = 1``, so the two
ramps that meet at a face sum to one and the tensor-product weights are an exact partition of
unity, ``sum_j w_j(x) = 1`` for every ``x``: no normalisation is needed and the blend of experts
``f = sum_j w_j f_j`` has a continuous value, gradient and Hessian. With ``b <= c / 2`` a point
lies in the support of at most two cells per axis, ``2^d`` in all.

A cell's data region is every observation within Euclidean distance ``margin`` of its support
(the cell grown by ``b``), so an expert sees all data within ``margin`` of any point it serves.
"""

from __future__ import annotations

import itertools
import math

import torch


def smoothstep(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``S(t)``, ``S'(t)``, ``S''(t)`` of the quintic smoothstep, ``t`` clamped to ``[0, 1]``."""
    t = t.clamp(0.0, 1.0)
    t2 = t * t
    s = t2 * t * (10.0 + t * (-15.0 + 6.0 * t))
    ds = 30.0 * t2 * (1.0 - t).square()
    d2s = 60.0 * t * (1.0 - t) * (1.0 - 2.0 * t)
    return s, ds, d2s


def combos(d: int, device: torch.device) -> torch.Tensor:
    """`(2^d, d)` 0/1 table: which of the two candidate cells each axis takes, per combination."""
    return torch.tensor(list(itertools.product((0, 1), repeat=d)), dtype=torch.long, device=device)


def query_cells(
    x: torch.Tensor, cell_size: float, blend: float, order: int
) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """The ``2^d`` cells whose support may contain each query, with the weights' derivatives.

    Args:
        x: Queries `(Q, d)`.
        cell_size: Cell side ``c``.
        blend: Half-width ``b`` of the ramps, ``0 < b <= c / 2``.
        order: 0 (weights), 1 (and gradients) or 2 (and Hessians).

    Returns:
        Integer cell coordinates `(Q, K, d)` with ``K = 2^d`` and ``[w (Q, K), grad (Q, K, d),
        hess (Q, K, d, d)][: order + 1]``. Entries with ``w = 0`` have zero derivatives too.
    """
    Q, d = x.shape
    j0 = torch.floor(x / cell_size)
    u = x - j0 * cell_size  # position in the own cell, [0, c)
    lower = u < 0.5 * cell_size  # the nearer face: the lower one (neighbour j0 - 1) or upper
    side = torch.where(lower, -1.0, 1.0).to(x.dtype)
    t = torch.where(lower, u + blend, cell_size - u + blend) / (2.0 * blend)
    dt = -side / (2.0 * blend)  # dt/dx
    s, ds, d2s = smoothstep(t)
    # own cell takes S(t), the neighbour S(1 - t) = 1 - S(t), evaluated as S(1 - t) so that it
    # does not round to 0 while its derivatives are still nonzero (S(1 - t) ~ 10 (1 - t)^3)
    sn, dsn, d2sn = smoothstep(1.0 - t)
    W = torch.stack([s, sn], -1)  # (Q, d, 2)
    W1 = torch.stack([ds * dt, -dsn * dt], -1)
    W2 = torch.stack([d2s * dt.square(), d2sn * dt.square()], -1)
    idx = torch.stack([j0, j0 + side], -1).long()  # (Q, d, 2)

    sel = combos(d, x.device)  # (K, d)
    ax = torch.arange(d, device=x.device)

    def pick(t: torch.Tensor) -> torch.Tensor:  # (Q, d, 2) -> (Q, K, d)
        return t[:, ax, sel]

    cells = pick(idx)
    Wc = pick(W)
    outs = [Wc.prod(-1)]
    if order >= 1:
        W1c = pick(W1)
        grads = []
        for a in range(d):
            f = Wc.clone()
            f[..., a] = W1c[..., a]
            grads.append(f.prod(-1))
        outs.append(torch.stack(grads, -1))
    if order >= 2:
        W2c = pick(W2)
        H = x.new_zeros(Q, sel.shape[0], d, d)
        for a in range(d):
            for b in range(a, d):
                f = Wc.clone()
                if a == b:
                    f[..., a] = W2c[..., a]
                else:
                    f[..., a] = W1c[..., a]
                    f[..., b] = W1c[..., b]
                H[..., a, b] = f.prod(-1)
                H[..., b, a] = H[..., a, b]
        outs.append(H)
    return cells, outs


def data_cells(
    points: torch.Tensor, cell_size: float, blend: float, margin: float, chunk: int = 1 << 15
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every (point, cell) pair with the point in the cell's data region.

    A point belongs to cell ``j`` when its Euclidean distance to the cell's support
    ``[j c - b, (j + 1) c + b]^d`` is at most ``margin``.

    Args:
        points: `(P, d)` observation sites.
        cell_size: Cell side ``c``.
        blend: Ramp half-width ``b``.
        margin: Data margin beyond the support.
        chunk: Points processed at once (bounds the `(chunk, K^d, d)` temporaries).

    Returns:
        Point indices `(R,)` and integer cell coordinates `(R, d)` of the pairs.
    """
    P, d = points.shape
    reach = blend + margin
    span = math.ceil(2.0 * reach / cell_size) + 2
    offs = torch.tensor(
        list(itertools.product(range(span), repeat=d)), dtype=torch.long, device=points.device
    )  # (K, d)
    idx_out = [torch.zeros(0, dtype=torch.long, device=points.device)]
    cell_out = [torch.zeros(0, d, dtype=torch.long, device=points.device)]
    for s in range(0, P, chunk):
        p = points[s : s + chunk]
        jlo = torch.floor((p - reach) / cell_size).long()
        cells = jlo.unsqueeze(1) + offs  # (p, K, d)
        lo = cells.to(p.dtype) * cell_size - blend
        hi = lo + (cell_size + 2.0 * blend)
        q = p.unsqueeze(1)
        gap = (lo - q).clamp_min(0.0) + (q - hi).clamp_min(0.0)
        keep = gap.square().sum(-1) <= margin * margin
        i, k = keep.nonzero(as_tuple=True)
        idx_out.append(i + s)
        cell_out.append(cells[i, k])
    return torch.cat(idx_out), torch.cat(cell_out)


def thin(points: torch.Tensor, mask: torch.Tensor, spacing: float) -> torch.Tensor:
    """A spatially even subset: per object, the unmasked point nearest each occupied cube's centre.

    Cubes of side ``spacing`` tile space from the origin (as the cells do), so the subset keeps
    about one point per ``spacing^2`` of a sampled surface, whatever the sampling density.

    Args:
        points: `(B, N, d)` observation sites.
        mask: `(B, N)` bool, True where the observation is real.
        spacing: Side of the cubes, > 0.

    Returns:
        `(B, N)` bool, True for the kept points (a subset of ``mask``).
    """
    B, N, d = points.shape
    b, i = mask.nonzero(as_tuple=True)
    keep = torch.zeros(B, N, dtype=torch.bool, device=points.device)
    if b.numel() == 0:
        return keep
    p = points[b, i]
    j = torch.floor(p / spacing)
    dist = (p - (j + 0.5) * spacing).norm(dim=-1)
    rows = torch.cat([b.unsqueeze(-1), j.long()], -1)
    _, inv = torch.unique(rows, dim=0, return_inverse=True)
    o = torch.argsort(dist, stable=True)
    o = o[torch.argsort(inv[o], stable=True)]  # by cube, nearest to its centre first
    first = torch.ones_like(o, dtype=torch.bool)
    first[1:] = inv[o][1:] != inv[o][:-1]
    keep[b[o[first]], i[o[first]]] = True
    return keep
