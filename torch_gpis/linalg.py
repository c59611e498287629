"""Robust Cholesky factorisation with escalating, per-batch-member jitter."""

from __future__ import annotations

import warnings

import torch

from torch_gpis.errors import NotPSDError, NumericalWarning

# Relative jitter (times the mean diagonal) tried first, per dtype; it grows x10 per retry.
DEFAULT_JITTER = {
    torch.float64: 1e-10,
    torch.float32: 1e-6,
    torch.float16: 1e-3,
    torch.bfloat16: 1e-2,
}


def robust_cholesky(
    A: torch.Tensor, jitter: float | None = None, max_tries: int = 6, name: str = "covariance"
) -> torch.Tensor:
    """Lower Cholesky factor of a batch of SPD matrices, adding jitter only where needed.

    Batch members that factor cleanly are returned exactly; for the others a diagonal jitter of
    ``jitter * mean(diag)`` is added and multiplied by 10 on each failure, with a
    :class:`NumericalWarning` each time.

    Args:
        A: Symmetric matrices `(..., n, n)`.
        jitter: First relative jitter; default from :data:`DEFAULT_JITTER` for ``A.dtype``.
        max_tries: Number of jitter escalations before giving up.
        name: What ``A`` is, for messages.

    Returns:
        ``L`` `(..., n, n)` with ``L L^T = A + jitter I``.

    Raises:
        NotPSDError: If some member still fails at the largest jitter.
    """
    L, info = torch.linalg.cholesky_ex(A)
    failed = info > 0
    if not bool(failed.any()):
        return L
    base = DEFAULT_JITTER.get(A.dtype, 1e-6) if jitter is None else jitter
    scale = A.diagonal(dim1=-2, dim2=-1).mean(-1).abs().clamp_min(torch.finfo(A.dtype).tiny)
    eye = torch.eye(A.shape[-1], device=A.device, dtype=A.dtype)
    for i in range(max_tries):
        eps = base * 10.0**i
        warnings.warn(
            f"{name} not positive definite for {int(failed.sum())} batch member(s); "
            f"adding jitter {eps:.1e} x mean diagonal",
            NumericalWarning,
            stacklevel=3,
        )
        add = (failed.to(A.dtype) * scale * eps)[..., None, None] * eye
        L_new, info = torch.linalg.cholesky_ex(A + add)
        L = torch.where(failed[..., None, None], L_new, L)
        failed = failed & (info > 0)
        if not bool(failed.any()):
            return L
    raise NotPSDError(
        f"{name} is not positive definite for {int(failed.sum())} batch member(s) even with "
        f"jitter {base * 10.0 ** (max_tries - 1):.1e} x mean diagonal; check for NaN, duplicate "
        "points with zero noise, or a far too long length scale"
    )
