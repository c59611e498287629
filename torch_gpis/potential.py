"""The interface every implicit shape potential offers (GP posteriors and parametric shapes).

A potential ``f: R^d -> R`` is negative inside the object, zero on its surface and positive
outside (tending to the bias, 1, far away). The controller only ever talks to this interface, so
it cannot tell a GP posterior from a parametric sphere.
"""

from __future__ import annotations

import copy
from abc import ABC, abstractmethod

import torch
from torch import nn


class Potential(ABC):
    """Abstract implicit shape potential evaluated at batched query points.

    Subclasses implement the four properties below and :meth:`mean_grad_hess`; :meth:`mean`
    and :meth:`mean_and_grad` default to slicing it and should be overridden when a cheaper
    path exists. :meth:`to` has a default that suits potentials whose state is tensors,
    modules and other potentials held as attributes.

    Queries `(..., M, d)` broadcast against :attr:`batch_shape`; they must have
    :attr:`dtype` and live on :attr:`device`.
    """

    @property
    @abstractmethod
    def dim(self) -> int:
        """The input dimension ``d``."""

    @property
    @abstractmethod
    def batch_shape(self) -> torch.Size:
        """The batch of objects ``(...)`` this potential describes (``()`` for one object)."""

    @property
    @abstractmethod
    def dtype(self) -> torch.dtype:
        """The floating dtype of its parameters, of the queries it takes and of its values."""

    @property
    @abstractmethod
    def device(self) -> torch.device:
        """The device of its parameters, of the queries it takes and of its values."""

    def to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> Potential:
        """A copy on another device and/or floating dtype; ``self`` is unchanged.

        The default copies the object and converts its attributes: floating tensors get
        ``dtype`` and ``device``, other tensors ``device``, modules and potentials are copied
        the same way, lists and tuples element by element.
        """
        new = copy.copy(self)
        for key, value in vars(self).items():
            setattr(new, key, _moved(value, device, dtype))
        return new

    @abstractmethod
    def mean_grad_hess(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Value, gradient and Hessian of the potential.

        Args:
            x: Query points, a `(..., M, d)` tensor.

        Returns:
            ``f`` of shape `(..., M)`, ``grad f`` of shape `(..., M, d)` and the Hessian of shape
            `(..., M, d, d)`.
        """

    def mean_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Value `(..., M)` and gradient `(..., M, d)` at query points `(..., M, d)`."""
        f, g, _ = self.mean_grad_hess(x)
        return f, g

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """Value `(..., M)` at query points `(..., M, d)`."""
        return self.mean_and_grad(x)[0]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Alias of :meth:`mean`."""
        return self.mean(x)


def _moved(value, device, dtype):
    """``value`` converted for :meth:`Potential.to` (see there)."""
    if torch.is_tensor(value):
        return value.to(device=device, dtype=dtype if value.is_floating_point() else None)
    if isinstance(value, Potential):
        return value.to(device=device, dtype=dtype)
    if isinstance(value, nn.Module):
        mover = getattr(value, "copy_to", None)
        return (
            mover(device, dtype) if mover else copy.deepcopy(value).to(device=device, dtype=dtype)
        )
    if isinstance(value, (list, tuple)):
        return type(value)(_moved(v, device, dtype) for v in value)
    return value
