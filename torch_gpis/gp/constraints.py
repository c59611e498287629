"""Smooth constraints that map an unconstrained raw parameter onto a positive range.

A kernel stores each hyperparameter as an unconstrained ``raw`` tensor and reads it through a
constraint, so an optimiser can move ``raw`` anywhere while the value stays admissible. Every
map here is smooth and strictly monotone, so its gradient never vanishes at a bound (a clamp
has zero gradient there, and an optimiser stuck at it cannot come back). See docs/model.md.

- :class:`Positive`: ``lower + softplus(raw)`` (steps of roughly constant size in the value),
  or ``lower + exp(raw)`` with ``log=True`` (steps of constant *relative* size).
- :class:`Interval`: ``lower + (upper - lower) * sigmoid(raw)``, or the same on the log scale
  with ``log=True`` (``log value`` moves between ``log lower`` and ``log upper``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from torch_gpis.errors import InputDataError


@dataclass(frozen=True)
class Positive:
    """``value = lower + softplus(raw)`` (or ``lower + exp(raw)`` with ``log=True``).

    Attributes:
        lower: Lower bound (>= 0), approached smoothly and never reached.
        log: Use ``exp`` instead of ``softplus`` (scale-free steps for an optimiser).
    """

    lower: float = 0.0
    log: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lower) and self.lower >= 0):
            raise InputDataError(f"`lower` must be finite and >= 0, got {self.lower}")

    def transform(self, raw: torch.Tensor) -> torch.Tensor:
        """The constrained value of ``raw`` (any shape)."""
        return self.lower + (raw.exp() if self.log else F.softplus(raw))

    def inverse(self, value: torch.Tensor) -> torch.Tensor:
        """The raw tensor whose value is ``value``; every entry must exceed ``lower``."""
        x = value - self.lower
        if bool((x <= 0).any()):
            raise InputDataError(f"value must be > {self.lower:g}, got {value}")
        # softplus^-1(x) = x + log(1 - exp(-x)), stable for small and large x
        return x.log() if self.log else x + torch.log(-torch.expm1(-x))

    def admits(self, value: torch.Tensor) -> torch.Tensor:
        """Bool tensor: which entries of ``value`` the constraint can represent."""
        return value > self.lower


@dataclass(frozen=True)
class Interval:
    """``value = lower + (upper - lower) sigmoid(raw)`` (on the log scale with ``log=True``).

    Attributes:
        lower: Lower bound (> 0 with ``log=True``).
        upper: Upper bound (> lower).
        log: Interpolate ``log value`` between ``log lower`` and ``log upper``.
    """

    lower: float
    upper: float
    log: bool = False

    def __post_init__(self) -> None:
        ok = math.isfinite(self.lower) and math.isfinite(self.upper) and self.upper > self.lower
        if not ok or (self.log and self.lower <= 0):
            raise InputDataError(
                f"an Interval needs finite lower < upper (lower > 0 on the log scale), got "
                f"({self.lower}, {self.upper}, log={self.log})"
            )

    def _ends(self) -> tuple[float, float]:
        if self.log:
            return math.log(self.lower), math.log(self.upper)
        return self.lower, self.upper

    def transform(self, raw: torch.Tensor) -> torch.Tensor:
        """The constrained value of ``raw`` (any shape)."""
        lo, hi = self._ends()
        v = lo + (hi - lo) * torch.sigmoid(raw)
        return v.exp() if self.log else v

    def inverse(self, value: torch.Tensor) -> torch.Tensor:
        """The raw tensor whose value is ``value``; every entry must lie strictly inside."""
        if bool(((value <= self.lower) | (value >= self.upper)).any()):
            raise InputDataError(
                f"value must lie strictly inside ({self.lower:g}, {self.upper:g}), got {value}"
            )
        lo, hi = self._ends()
        u = ((value.log() if self.log else value) - lo) / (hi - lo)
        return torch.logit(u)

    def admits(self, value: torch.Tensor) -> torch.Tensor:
        """Bool tensor: which entries of ``value`` the constraint can represent."""
        return (value > self.lower) & (value < self.upper)


Constraint = Positive | Interval

__all__ = ["Constraint", "Interval", "Positive"]
