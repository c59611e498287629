"""Index helpers for padded batches, whose masks mark the real entries."""

from __future__ import annotations

import torch


def true_first(mask: torch.Tensor) -> torch.Tensor:
    """Indices `(..., N)` that put the True entries of ``mask`` `(..., N)` first.

    A stable sort, so each kind keeps its order: gathering with the first ``k`` indices takes a
    member's real entries before its padding.
    """
    return torch.sort((~mask).to(torch.int8), dim=-1, stable=True).indices
