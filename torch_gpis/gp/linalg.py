"""Robust Cholesky factorisation with escalating, per-batch-member jitter."""

from __future__ import annotations

import warnings
from collections.abc import Callable

import torch

from torch_gpis._validation import broadcast_shapes
from torch_gpis.errors import NotPSDError, NumericalWarning

# Relative jitter (times the mean diagonal) tried first, per dtype; it grows x10 per retry.
DEFAULT_JITTER = {
    torch.float64: 1e-10,
    torch.float32: 1e-6,
    torch.float16: 1e-3,
    torch.bfloat16: 1e-2,
}


def _overwritable(A: torch.Tensor) -> bool:
    """Whether ``A`` may be factored in place: contiguous, not tracked by autograd or torch.func."""
    return (
        A.is_contiguous()
        and A.dim() >= 2
        and not (torch.is_grad_enabled() and A.requires_grad)
        and not torch._C._are_functorch_transforms_active()
    )


def robust_cholesky(
    A: torch.Tensor,
    jitter: float | None = None,
    max_tries: int = 6,
    name: str = "covariance",
    remake: Callable[[], torch.Tensor] | None = None,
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
        remake: Given, ``A`` is a fresh matrix the caller gives up: it is factored in place,
            its memory becomes ``L`` (no second `(..., n, n)` buffer, whose fresh pages would
            fault on every call; the upper triangle is read instead of the lower, the same up
            to rounding for a computed symmetric matrix), and ``remake()`` must build ``A``
            again should some member need jitter. Ignored (``A`` kept) where ``A`` is not
            contiguous or autograd or a ``torch.func`` transform tracks it.

    Returns:
        ``L`` `(..., n, n)` with ``L L^T = A + jitter I``.

    Raises:
        NotPSDError: If some member still fails at the largest jitter.
    """
    if remake is not None and _overwritable(A):
        # A row-major symmetric matrix is its own transpose in column-major order, the layout
        # LAPACK factors in place; the upper triangle is zeroed as in the out-of-place call
        At = A.mT
        info = torch.empty(0, dtype=torch.int32, device=A.device)
        L, info = torch.linalg.cholesky_ex(At, out=(At, info))
        failed = info > 0
        if not bool(failed.any()):
            return L
        A = remake()  # the failed members were overwritten
    else:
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


def solve_lower(L: torch.Tensor, B: torch.Tensor, transpose: bool = False) -> torch.Tensor:
    """``L^-1 B`` (or ``L^-T B``) for lower-triangular ``L`` `(..., n, n)`, ``B`` `(..., n, k)`.

    A single right-hand side is solved as two on the CPU: the threaded MKL triangular solve
    behind torch was measured ~20x slower for k = 1 than for k = 2 at n = 8000.
    """
    A = L.mT if transpose else L
    if B.shape[-1] == 1 and B.device.type == "cpu":
        X = torch.linalg.solve_triangular(A, torch.cat([B, B], -1), upper=transpose)
        return X[..., :1]
    return torch.linalg.solve_triangular(A, B, upper=transpose)


class BlockCholesky:
    """A lower Cholesky factor stored as block rows, so it can grow without copying.

    Block row ``i`` is ``[L_i1, ..., L_ii]``, a `(..., k_i, n_i)` tensor with ``n_i`` the number
    of rows up to and including block ``i``. :meth:`extend` appends one block row in ``O(n k)``
    memory; the existing blocks are shared, never copied (an ``(n + k)^2`` copy of the factor
    would cost more than the whole ``O(n^2 k)`` update). Solves run block forward/backward
    substitution, which for one block is a single triangular solve.

    Args:
        rows: The block rows, first one `(..., n_1, n_1)`.
    """

    def __init__(self, rows: list[torch.Tensor]):
        self.rows = rows
        self.sizes = [r.shape[-2] for r in rows]
        self.offsets = [0]
        for k in self.sizes:
            self.offsets.append(self.offsets[-1] + k)

    @property
    def n(self) -> int:
        """Total size of the factor."""
        return self.offsets[-1]

    @property
    def batch_shape(self) -> torch.Size:
        """Leading dimensions of the factor."""
        return self.rows[0].shape[:-2]

    def diag_block(self, i: int) -> torch.Tensor:
        """``L_ii`` `(..., k_i, k_i)`."""
        return self.rows[i][..., self.offsets[i] : self.offsets[i + 1]]

    def extend(self, row: torch.Tensor) -> BlockCholesky:
        """A new factor with the block row ``[L_21, L_22]`` `(..., k, n + k)` appended."""
        if row.shape[-1] != self.n + row.shape[-2]:
            raise ValueError(f"block row must have {self.n} + k columns, got {tuple(row.shape)}")
        return BlockCholesky(self.rows + [row])

    def dense(self) -> torch.Tensor:
        """The full `(..., n, n)` factor (for tests and small problems)."""
        n = self.n
        batch = broadcast_shapes(*[r.shape[:-2] for r in self.rows])
        pad = [torch.nn.functional.pad(r, (0, n - r.shape[-1])) for r in self.rows]
        return torch.cat([p.expand(batch + p.shape[-2:]) for p in pad], -2)

    def logdet_half(self) -> torch.Tensor:
        """``sum log diag L`` (half the log determinant of ``L L^T``), `batch_shape`."""
        return sum(
            torch.log(self.diag_block(i).diagonal(dim1=-2, dim2=-1)).sum(-1)
            for i in range(len(self.rows))
        )

    def solve(self, B: torch.Tensor) -> torch.Tensor:
        """``L^-1 B`` for ``B`` `(..., n, m)` (forward substitution over blocks)."""
        xs: list[torch.Tensor] = []
        for i, row in enumerate(self.rows):
            o, k = self.offsets[i], self.sizes[i]
            rhs = B[..., o : o + k, :]
            if i:
                rhs = rhs - row[..., :o] @ torch.cat(xs, -2)
            xs.append(solve_lower(self.diag_block(i), rhs))
        return torch.cat(xs, -2) if len(xs) > 1 else xs[0]

    def solve_t(self, B: torch.Tensor) -> torch.Tensor:
        """``L^-T B`` for ``B`` `(..., n, m)` (backward substitution over blocks)."""
        nb = len(self.rows)
        xs: list[torch.Tensor | None] = [None] * nb
        acc = None  # sum_{j > i} L_ji^T X_j restricted to the first offsets[i+1] rows
        for i in reversed(range(nb)):
            o, k = self.offsets[i], self.sizes[i]
            rhs = B[..., o : o + k, :]
            if acc is not None:
                rhs = rhs - acc[..., o : o + k, :]
            xs[i] = solve_lower(self.diag_block(i), rhs, transpose=True)
            if i:
                upd = self.rows[i][..., :o].mT @ xs[i]  # (..., o, m)
                acc = upd if acc is None else acc[..., :o, :] + upd
        return torch.cat(xs, -2) if nb > 1 else xs[0]

    def solve_rows(self, K: torch.Tensor) -> torch.Tensor:
        """``K L^-T`` for ``K`` `(..., M, n)`: each row's ``L^-1 k`` (right-side substitution)."""
        xs: list[torch.Tensor] = []
        for i, row in enumerate(self.rows):
            o, k = self.offsets[i], self.sizes[i]
            rhs = K[..., o : o + k]
            if i:
                rhs = rhs - torch.cat(xs, -1) @ row[..., :o].mT
            D = self.diag_block(i)
            D = D.expand(rhs.shape[:-2] + D.shape[-2:])
            xs.append(torch.linalg.solve_triangular(D.mT, rhs, upper=True, left=False))
        return torch.cat(xs, -1) if len(xs) > 1 else xs[0]

    def cholesky_solve(self, b: torch.Tensor) -> torch.Tensor:
        """``(L L^T)^-1 b`` for vectors ``b`` `(..., n)`."""
        return self.solve_t(self.solve(b.unsqueeze(-1))).squeeze(-1)
