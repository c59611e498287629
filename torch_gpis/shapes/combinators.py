"""Potential combinators: several potentials as one batch, an offset level set, inflation."""

from __future__ import annotations

import torch

from torch_gpis.errors import InputDataError
from torch_gpis.potential import Potential
from torch_gpis.shapes.parametric import Box, Cylinder, ParametricShape, Sphere


class ConcatPotential(Potential):
    """Potentials with batch shapes `(b_i,)` seen as one potential of batch `(sum b_i,)`.

    Used when the environments of one batch hold different parametric classes (a box next to a
    ball); each part is evaluated, batched, on its rows of the queries.

    Args:
        parts: Potentials, each with a one-dimensional batch shape.
        rows: The batch rows each part serves (``rows[i]`` has ``b_i`` entries, all rows
            together a permutation of ``range(sum b_i)``); default: consecutive slices.
    """

    def __init__(self, parts: list[Potential], rows: list[list[int]] | None = None) -> None:
        if not parts:
            raise InputDataError("`parts` must hold at least one potential")
        for p in parts[1:]:
            if (p.dim, p.dtype, p.device) != (parts[0].dim, parts[0].dtype, parts[0].device):
                raise InputDataError("`parts` must share dim, dtype and device")
        if any(len(p.batch_shape) != 1 for p in parts):
            raise InputDataError("every part needs a one-dimensional batch shape")
        self.parts = parts
        self.sizes = [int(p.batch_shape[0]) for p in parts]
        if rows is None:
            starts = [sum(self.sizes[:i]) for i in range(len(parts))]
            rows = [list(range(a, a + n)) for a, n in zip(starts, self.sizes, strict=True)]
        if [len(r) for r in rows] != self.sizes or sorted(sum(rows, [])) != list(
            range(sum(self.sizes))
        ):
            raise InputDataError("`rows` must split range(B) into the parts' batch sizes")
        # on the parts' device (to() moves them with the parts): no copy per call
        dev = parts[0].device
        self.rows = [torch.tensor(r, dtype=torch.long, device=dev) for r in rows]
        self._inverse = torch.argsort(torch.cat(self.rows))

    def mean_grad_hess(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Value `(B, M)`, gradient `(B, M, d)`, Hessian `(B, M, d, d)` at `(B, M, d)`."""
        inv = self._inverse.to(x.device)  # a no-op on the parts' device
        outs = [p.mean_grad_hess(x[r.to(x.device)]) for p, r in zip(self.parts, self.rows,
                                                                      strict=True)]  # fmt: skip
        return tuple(torch.cat(o)[inv] for o in zip(*outs, strict=True))

    @property
    def dim(self) -> int:
        """Input dimension ``d`` (shared by the parts)."""
        return self.parts[0].dim

    @property
    def batch_shape(self) -> torch.Size:
        """`(B,)`."""
        return torch.Size([sum(self.sizes)])

    @property
    def dtype(self) -> torch.dtype:
        """The parts' dtype."""
        return self.parts[0].dtype

    @property
    def device(self) -> torch.device:
        """The parts' device."""
        return self.parts[0].device


class DerivedPotential(Potential):
    """A potential computed pointwise from one base potential (``self.base``).

    The protocol's ``dim``, ``batch_shape``, ``dtype`` and ``device`` are the base's; a subclass
    sets ``self.base`` and implements :meth:`mean_grad_hess`.
    """

    base: Potential

    @property
    def dim(self) -> int:
        """The base potential's input dimension."""
        return self.base.dim

    @property
    def batch_shape(self) -> torch.Size:
        """The base potential's batch shape."""
        return self.base.batch_shape

    @property
    def dtype(self) -> torch.dtype:
        """The base potential's dtype."""
        return self.base.dtype

    @property
    def device(self) -> torch.device:
        """The base potential's device."""
        return self.base.device


class OffsetPotential(DerivedPotential):
    """``f(x) - offset``: the zero level moved outwards by about ``offset / |grad f|``.

    The episodes drive the reach controller on a slightly inflated estimate so that the
    fingertips arrive a little off the surface (a real phalanx is thicker than its tip point
    and a fingertip that slides along the object pushes it over); the closing phase then makes
    the contact.

    Args:
        base: The potential.
        offset: Value subtracted: a float or a tensor broadcasting with the values, e.g.
            `(B, 1)` for one offset per batch member.
    """

    def __init__(self, base: Potential, offset: float | torch.Tensor) -> None:
        self.base = base
        self.offset = offset

    def mean_grad_hess(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Value `(..., M)`, gradient `(..., M, d)`, Hessian `(..., M, d, d)`."""
        f, g, h = self.base.mean_grad_hess(x)
        return f - self.offset, g, h


def inflate(shape: ParametricShape, delta: float) -> ParametricShape:
    """The same parametric shape grown by ``delta`` metres on every side (bottom kept)."""
    if isinstance(shape, Sphere):
        return Sphere(shape.center, shape.radius + delta)
    if isinstance(shape, Box):
        c = shape.center.clone()
        c[..., 2] += delta / 2
        grow = torch.tensor([delta, delta, delta / 2], dtype=c.dtype, device=c.device)
        he = shape.half_extents + grow
        return Box(c, he, yaw=shape.yaw)
    c = shape.center.clone()
    c[..., 2] += delta / 2
    return Cylinder(c, shape.radius + delta, shape.half_height + delta / 2, yaw=shape.yaw)


def concat_shapes(shapes: list[ParametricShape]) -> Potential:
    """One potential for per-environment shapes (batch `(1,)` each), grouping equal classes.

    Shapes of one class merge into one batched shape; mixed classes become a
    :class:`ConcatPotential` of one batched shape per class (not one part per environment,
    whose per-call cost would grow with the batch).
    """
    groups: dict[type, list[int]] = {}
    for i, s in enumerate(shapes):
        groups.setdefault(type(s), []).append(i)
    merged = [_merge([shapes[i] for i in rows]) for rows in groups.values()]
    if len(merged) == 1:
        return merged[0]
    return ConcatPotential(merged, list(groups.values()))


def _merge(shapes: list[ParametricShape]) -> ParametricShape:
    """Shapes of one class with batch `(1,)` each as one shape of batch `(n,)`."""

    def cat(name: str, vec: bool = False) -> torch.Tensor:
        parts = []
        for s in shapes:
            t = getattr(s, name)
            parts.append(t.expand(s.batch_shape + (t.shape[-1:] if vec else ())))
        return torch.cat(parts)

    kind = type(shapes[0])
    if kind is Sphere:
        return Sphere(cat("center", True), cat("radius"))
    if kind is Box:
        return Box(cat("center", True), cat("half_extents", True), yaw=cat("yaw"))
    if kind is Cylinder:
        return Cylinder(cat("center", True), cat("radius"), cat("half_height"), yaw=cat("yaw"))
    raise InputDataError(f"cannot batch shapes of class {kind.__name__}")
