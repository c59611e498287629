"""The interface every implicit shape potential offers (GP posteriors and parametric shapes).

A potential ``f: R^d -> R`` is negative inside the object, zero on its surface and positive
outside (tending to the bias, 1, far away). The controller only ever talks to this interface, so
it cannot tell a GP posterior from a parametric sphere.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch


class Potential(ABC):
    """Abstract implicit shape potential evaluated at batched query points.

    Subclasses implement :meth:`mean_grad_hess`; :meth:`mean` and :meth:`mean_and_grad` default
    to slicing it and should be overridden when a cheaper path exists.

    Attributes:
        dim: The input dimension ``d``.
    """

    dim: int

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
