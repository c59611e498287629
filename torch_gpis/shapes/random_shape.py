"""Random objects drawn from the GP prior (random Fourier features, Matheron's rule)."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch

from torch_gpis._validation import (
    check_points,
    check_same_device_dtype,
)
from torch_gpis.errors import InputDataError, NotPSDError, NumericalWarning, ShapeError
from torch_gpis.gp.kernels import SquaredExponential
from torch_gpis.gp.pathwise import PathwiseSample, draw_features
from torch_gpis.potential import Potential


@dataclass(frozen=True)
class RandomShapeConfig:
    """Tuned caps of :class:`RandomShape`; each field says why it has its value.

    Attributes:
        max_chunk_elements: Elements of the largest per-chunk `(B, m, D)` feature temporary of
            a query: bounds the memory of a grid evaluation, large enough for matmul speed.
        boundary_points_max_2d: Conditioning points per domain axis at most in 1-D/2-D
            (about one per length scale keeps ``K(Z, Z)`` well conditioned).
        boundary_points_max_3d: The same cap in 3-D and up, where the boundary grid grows as
            ``res^(d-1)``: keeps the per-object Cholesky small.
        check_per_length_scale: Containment-check grid points per length scale: finer than
            the features vary, so a blob touching the boundary is seen.
        check_min: Fewest containment-check points per axis.
        check_max_2d: Most containment-check points per axis in 1-D/2-D.
        check_max_3d: Most in 3-D and up (the check grid is ``res^d``).
        jitter_float64: Diagonal jitter of ``K(Z, Z)`` relative to the variance, float64:
            the boundary points are noise-free observations of a smooth function.
        jitter_float32: The same in float32 (its round-off is ~1e-7 of the variance).
    """

    max_chunk_elements: int = 2**22
    boundary_points_max_2d: int = 64
    boundary_points_max_3d: int = 12
    check_per_length_scale: float = 4.0
    check_min: int = 8
    check_max_2d: int = 64
    check_max_3d: int = 16
    jitter_float64: float = 1e-8
    jitter_float32: float = 1e-5


class RandomShape(Potential):
    """Random objects drawn from the GP prior, ``f ~ GP(mean, s2 exp(-|r|^2 / (2 l^2)))``.

    Each of ``B`` objects is a random-Fourier-feature prior sample ``g`` conditioned pathwise
    (Matheron's rule, noise-free) on ``f(center) = center_value < 0`` and, unless
    ``boundary_value`` is ``None``, on ``f = boundary_value`` at a grid of points on the
    boundary of the cube ``domain`` (spacing about one length scale):
    ``f(x) = g(x) + k(x, Z) K(Z, Z)^-1 (y - g(Z))`` (the features and the correction are those
    of :mod:`torch_gpis.gp.pathwise`, shared with posterior samples). That is an exact sample of
    the GP posterior given those values (up to the finite number of features), so the object
    always contains ``center`` and rarely reaches the boundary. Samples whose negative region
    still touches the boundary on a check grid are redrawn, at most ``max_rounds`` times; a
    :class:`~torch_gpis.errors.NumericalWarning` names those that still fail. Smaller
    ``length_scale`` gives more complex shapes (the paper's Fig. 4); other negative blobs away
    from the centre are part of the prior and are kept.

    Args:
        batch: Number of objects ``B``; the batch shape is ``(B,)``.
        dim: Dimension ``d``.
        length_scale: Kernel length scale ``l`` (the paper's ``sigma_w``).
        variance: Kernel variance ``s2`` (the paper's ``sigma_p^2``).
        prior_mean: Constant prior mean (1: empty space is likely).
        num_features: Number of random features ``D``.
        domain: ``(low, high)`` of the cube ``[low, high]^d`` the objects must lie in.
        center: `(d,)` or `(B, d)` point forced inside; default the domain centre.
        center_value: Value forced at ``center`` (negative), default ``-prior_mean``.
        boundary_value: Value forced on the domain boundary (default 1, the default prior
            mean: empty space), or ``None`` to leave the boundary free.
        max_rounds: Redraw rounds for samples that reach the boundary (0 disables the check).
        check_resolution: Grid points per axis of the containment check.
        generator: Optional generator for reproducibility.
        dtype: Floating dtype (default the torch default).
        device: Device.
        config: A :class:`RandomShapeConfig` (caps and jitter).
    """

    def __init__(
        self,
        batch: int,
        dim: int,
        length_scale: float,
        variance: float = 1.0,
        prior_mean: float = 1.0,
        num_features: int = 1024,
        domain: tuple[float, float] = (-1.0, 1.0),
        center: torch.Tensor | None = None,
        center_value: float | None = None,
        boundary_value: float | None = 1.0,
        max_rounds: int = 10,
        check_resolution: int | None = None,
        generator: torch.Generator | None = None,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
        config: RandomShapeConfig | None = None,
    ) -> None:
        self.config = cfg = config or RandomShapeConfig()
        for name, v in (("batch", batch), ("dim", dim), ("num_features", num_features)):
            if not isinstance(v, int) or v < 1:
                raise InputDataError(f"`{name}` must be a positive int, got {v!r}")
        for name, v in (("length_scale", length_scale), ("variance", variance)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputDataError(f"`{name}` must be a finite float > 0, got {v!r}")
        lo, hi = float(domain[0]), float(domain[1])
        if not hi > lo:
            raise InputDataError(f"`domain` must be (low, high) with high > low, got {domain!r}")
        self._dim, self.length_scale, self.variance = dim, float(length_scale), float(variance)
        self._kernel = SquaredExponential(self.length_scale, self.variance)  # the prior's kernel
        self.prior_mean, self.domain = float(prior_mean), (lo, hi)
        self.center_value = -self.prior_mean if center_value is None else float(center_value)
        if self.center_value >= 0:
            raise InputDataError(f"`center_value` must be < 0, got {self.center_value}")
        dtype = dtype or torch.get_default_dtype()
        opts = {"dtype": dtype, "device": device}
        if center is None:
            center = torch.full((dim,), (lo + hi) / 2, **opts)
        check_points("center", center.reshape(-1, center.shape[-1]), d=dim)
        self.center = center.to(**opts).expand(batch, dim).clone()
        self._batch_shape = torch.Size([batch])
        self._generator = generator

        # Conditioning set Z (B, P, d) and its values y (B, P): the centre, then the boundary.
        z, y = self.center.unsqueeze(-2), torch.full((batch, 1), self.center_value, **opts)
        if boundary_value is not None:
            # about one point per length scale, capped (see RandomShapeConfig)
            cap = cfg.boundary_points_max_2d if dim <= 2 else cfg.boundary_points_max_3d
            res = max(3, min(cap, int(math.ceil((hi - lo) / length_scale)) + 1))
            zb = self._boundary_grid(res).expand(batch, -1, -1)
            z = torch.cat([z, zb], dim=-2)
            y = torch.cat([y, torch.full(zb.shape[:-1], float(boundary_value), **opts)], -1)
        self._z, self._y = z, y
        kzz = self._kernel(z, z)
        jitter = cfg.jitter_float64 if dtype == torch.float64 else cfg.jitter_float32
        jitter = jitter * self.variance
        eye = torch.eye(z.shape[-2], **opts)
        self._chol, info = torch.linalg.cholesky_ex(kzz + jitter * eye)
        if bool((info != 0).any()):
            raise NotPSDError(
                "RandomShape: K(Z, Z) of the conditioning set is not positive definite"
            )

        # the prior sample and Matheron's correction live in one shared pathwise sample
        self._num_features = num_features
        self._path: PathwiseSample | None = None
        self._draw(torch.ones(batch, dtype=torch.bool, device=device))
        if check_resolution is None:
            most = cfg.check_max_2d if dim <= 2 else cfg.check_max_3d
            per_l = int(cfg.check_per_length_scale * (hi - lo) / length_scale)
            check_resolution = max(cfg.check_min, min(most, per_l))
        bad = self._leaves_domain(check_resolution) if max_rounds > 0 else None
        for _ in range(max_rounds):
            if not bool(bad.any()):
                break
            self._draw(bad)
            bad = bad & self._leaves_domain(check_resolution)
        if bad is not None and bool(bad.any()):
            idx = bad.nonzero().flatten().tolist()
            warnings.warn(
                f"RandomShape: objects {idx} still reach the domain boundary after "
                f"{max_rounds} redraws; use a smaller length_scale or a larger domain",
                NumericalWarning,
                stacklevel=2,
            )

    @property
    def dim(self) -> int:
        """Input dimension ``d``."""
        return self._dim

    @property
    def batch_shape(self) -> torch.Size:
        """``(B,)``."""
        return self._batch_shape

    @property
    def dtype(self) -> torch.dtype:
        """Dtype of the features and the conditioning set."""
        return self.center.dtype

    @property
    def device(self) -> torch.device:
        """Device of the features and the conditioning set."""
        return self.center.device

    def _boundary_grid(self, res: int) -> torch.Tensor:
        """Points `(P, d)` of a ``res^d`` grid of the domain that lie on its boundary."""
        lo, hi = self.domain
        ax = torch.linspace(lo, hi, res, dtype=self.center.dtype, device=self.center.device)
        grid = torch.stack(torch.meshgrid(*[ax] * self.dim, indexing="ij"), -1)
        grid = grid.reshape(-1, self.dim)
        return grid[((grid == lo) | (grid == hi)).any(-1)]

    @property
    def omega(self) -> torch.Tensor:
        """Random-feature frequencies `(B, D, d)`."""
        return self._path.omega

    @property
    def phase(self) -> torch.Tensor:
        """Random-feature phases `(B, D)`."""
        return self._path.phase

    @property
    def weight(self) -> torch.Tensor:
        """Random-feature unit weights `(B, D)`."""
        return self._path.weight

    def _draw(self, which: torch.Tensor) -> None:
        """Redraw the features of the objects selected by the bool mask ``which`` `(B,)`."""
        k = int(which.sum())
        opts = {"dtype": self.center.dtype, "device": self.center.device}
        new = draw_features(
            self._kernel, (k,), self._num_features, self.dim, self._generator, **opts
        )
        if self._path is None:  # the first draw is of every object
            path = PathwiseSample(self._kernel, self.prior_mean, *new, self._z, None)
        else:
            path = self._path
            for name, t in zip(("omega", "phase", "weight"), new, strict=True):
                getattr(path, name)[which] = t
        # Matheron: alpha = K(Z, Z)^-1 (y - prior - prior sample at Z), noise-free.
        path.value_weights = None
        resid = self._y - path.mean(self._z)
        path.value_weights = torch.cholesky_solve(resid.unsqueeze(-1), self._chol).squeeze(-1)
        self._path = path

    def _leaves_domain(self, res: int) -> torch.Tensor:
        """`(B,)` bool: some boundary grid point of the domain has ``f <= 0``."""
        pts = self._boundary_grid(res)
        return (self.mean(pts.expand(self._batch_shape[0], -1, -1)) <= 0).any(-1)

    def _eval(self, x: torch.Tensor, order: int):
        check_points("x", x, d=self.dim)
        check_same_device_dtype("x", x, "center", self.center)
        if x.dim() > 3 or (x.dim() == 3 and x.shape[0] not in (1, self._batch_shape[0])):
            raise ShapeError(
                f"`x` must have shape (M, d) or (B, M, d) with B={self._batch_shape[0]}, "
                f"got {tuple(x.shape)}"
            )
        x = x.expand(self._batch_shape[0], *x.shape[-2:])
        # Chunk the queries so the (B, m, D) feature temporaries stay near the config's cap.
        per_query = self._batch_shape[0] * max(self.omega.shape[-2], self._z.shape[-2] * self.dim)
        m = max(1, self.config.max_chunk_elements // per_query)
        chunks = [self._path.terms(x[:, i : i + m], order) for i in range(0, x.shape[1], m)]
        return [torch.cat(parts, dim=1) for parts in zip(*chunks, strict=True)]

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """Value `(B, M)` at queries `(B, M, d)` or `(M, d)` (shared by all objects)."""
        return self._eval(x, 0)[0]

    def mean_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Value `(B, M)` and gradient `(B, M, d)` at queries `(B, M, d)` or `(M, d)`."""
        f, g = self._eval(x, 1)
        return f, g

    def mean_grad_hess(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Value `(B, M)`, gradient `(B, M, d)` and Hessian `(B, M, d, d)`."""
        f, g, h = self._eval(x, 2)
        return f, g, h
