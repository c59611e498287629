"""A batch of independent one-object potentials: row ``i`` of every answer is member ``i``'s alone.

The episodes' controller asks one potential of batch `(B,)` for all environments, and a
continuously batched run (docs/episodes.md#continuous-batching) replaces one environment's
estimate whenever its slot takes the next episode. A GP posterior batched by padding does not
suit that: its members' observations are padded to the longest one, and the padded size changes
the round-off of every member's kernel sums and factorisation (measured: a member's mean,
gradient and Hessian differ in the last bits between a padded size of 150 and 210, with or
without batch mates), so an episode's outcome would depend on its batch mates through the
chaotic contact physics. :class:`RowPotential` keeps each member as its own batch `(1,)`
potential (for a GP exactly the posterior a batch of one builds) and evaluates it on its own row
of the queries; parametric members (elementwise arithmetic, no padding) are evaluated merged per
class (:func:`~torch_gpis.shapes.combinators.concat_shapes`), which gives every row the same
bits as alone.
"""

from __future__ import annotations

import torch

from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.potential import Potential
from torch_gpis.shapes.combinators import concat_shapes
from torch_gpis.shapes.parametric import ParametricShape


class RowPotential(Potential):
    """Members with batch `(1,)` each, seen as one potential of batch `(B,)`.

    Args:
        members: One potential per row, each of batch shape `(1,)`.
    """

    def __init__(self, members: list[Potential]) -> None:
        if not members:
            raise InputDataError("`members` must hold at least one potential")
        for m in members:
            if tuple(m.batch_shape) != (1,):
                raise ShapeError(f"every member needs batch shape (1,), got {tuple(m.batch_shape)}")
        self.members = list(members)
        self._merged: Potential | None = None
        self._taken: dict[tuple[int, ...], RowPotential] = {}

    # ------------------------------------------------------------------------- properties
    @property
    def dim(self) -> int:
        """Input dimension ``d``."""
        return self.members[0].dim

    @property
    def batch_shape(self) -> torch.Size:
        """`(B,)`."""
        return torch.Size([len(self.members)])

    @property
    def dtype(self) -> torch.dtype:
        """The members' dtype."""
        return self.members[0].dtype

    @property
    def device(self) -> torch.device:
        """The members' device."""
        return self.members[0].device

    # ----------------------------------------------------------------------------- rows
    def take(self, rows: list[int]) -> RowPotential:
        """The members of ``rows``, in that order (cached until the members change)."""
        key = tuple(rows)
        if key not in self._taken:
            self._taken[key] = RowPotential([self.members[i] for i in rows])
        return self._taken[key]

    def replaced(self, row: int, member: Potential) -> RowPotential:
        """A copy whose member ``row`` is ``member`` (batch `(1,)`)."""
        members = list(self.members)
        members[row] = member
        return RowPotential(members)

    def _parametric(self) -> Potential | None:
        """The members merged per class when all are parametric shapes, else None."""
        if self._merged is None and all(isinstance(m, ParametricShape) for m in self.members):
            self._merged = concat_shapes(self.members)
        return self._merged

    def _check_rows(self, x: torch.Tensor) -> None:
        if x.dim() != 3 or x.shape[0] != len(self.members):
            raise ShapeError(
                f"`x` must have shape ({len(self.members)}, M, {self.dim}), got {tuple(x.shape)}"
            )

    def _rows(self, name: str, x: torch.Tensor):
        """``getattr(member, name)`` on each row of ``x`` `(B, M, d)`, concatenated."""
        self._check_rows(x)
        merged = self._parametric()
        if merged is not None:
            return getattr(merged, name)(x)
        outs = [getattr(m, name)(x[i : i + 1]) for i, m in enumerate(self.members)]
        if torch.is_tensor(outs[0]):
            return torch.cat(outs)
        return tuple(torch.cat(o) for o in zip(*outs, strict=True))

    # ------------------------------------------------------------------------ evaluation
    def mean_grad_hess(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Value `(B, M)`, gradient `(B, M, d)`, Hessian `(B, M, d, d)` at `(B, M, d)`."""
        return self._rows("mean_grad_hess", x)

    def mean_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Value `(B, M)` and gradient `(B, M, d)` at `(B, M, d)`."""
        return self._rows("mean_and_grad", x)

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """Value `(B, M)` at `(B, M, d)`."""
        return self._rows("mean", x)

    def variance(self, x: torch.Tensor) -> torch.Tensor:
        """Posterior variance `(B, M)` at `(B, M, d)` (GP members)."""
        return self._rows("variance", x)

    def covariance(self, x: torch.Tensor) -> torch.Tensor:
        """Joint posterior covariance `(B, M, M)` of each row's queries `(B, M, d)`.

        A member without ``covariance`` (local experts) gives its variances on the diagonal
        and zeros off it.
        """
        if self._parametric() is not None:
            raise InputDataError("parametric members have no posterior covariance")
        self._check_rows(x)
        outs = []
        for i, m in enumerate(self.members):
            xi = x[i : i + 1]
            cov = getattr(m, "covariance", None)
            outs.append(cov(xi) if cov is not None else torch.diag_embed(m.variance(xi)))
        return torch.cat(outs)

    def update(self, points: torch.Tensor, normals: torch.Tensor | None = None, **kwargs):
        """:meth:`Posterior.update` of each row with its own observations.

        Arguments as :meth:`Posterior.update` with a batch `(B,)` leading every tensor (`(B, K,
        ...)` observations, `(B,)` ``normal_scale``, noises `(B, K)` or `(B, 1)`); row ``i``
        takes the columns its ``mask`` (`(B, K)` bool, required) marks, so a member sees exactly
        the observations a batch of one would give it. Rows without any are left as they are.

        Returns:
            A new :class:`RowPotential`.
        """
        mask = kwargs.get("mask")
        if mask is None or mask.shape != points.shape[:2]:
            raise ShapeError("`mask` `(B, K)` is required: it says which columns each row takes")
        k = points.shape[1]
        members = list(self.members)
        for i in range(len(members)):
            cols = torch.nonzero(mask[i]).squeeze(-1)
            if cols.numel() == 0:
                continue

            def row(t, cols=cols, i=i):
                if not torch.is_tensor(t) or t.dim() == 0:
                    return t
                t = t[i : i + 1]
                return t[:, cols] if t.dim() >= 2 and t.shape[1] == k else t

            kw = {key: row(v) for key, v in kwargs.items()}
            members[i] = members[i].update(row(points), row(normals), **kw)
        return RowPotential(members)
