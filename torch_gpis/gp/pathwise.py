"""Function samples of a GP by pathwise conditioning on random Fourier features.

A prior sample is ``g(x) = a sum_j w_j cos(omega_j . x + b_j)`` with ``D`` features,
``a = sqrt(2 s2 / D)``, ``w_j ~ N(0, 1)``, ``b_j ~ U(0, 2 pi)`` and ``omega_j`` drawn from the
kernel's spectral density (Gaussian with covariance ``I / l^2`` for the squared exponential,
multivariate Student-t with 5 degrees of freedom and scale ``1 / l`` for Matérn 5/2). Matheron's
rule turns it into a posterior sample (observations as in docs/model.md):
``f_s(x) = m(x) + g(x) + k(x, X) K^-1 (y - g(X) - eps)`` with ``y`` the observed-minus-prior
residual, ``g(X)`` the sample's values and gradients at the observation sites (the posterior's
block order), ``eps ~ N(0, noise)`` and ``K`` the noisy Gram matrix. The correction is a
posterior-mean-like term, so it is evaluated by the kernel's contracted
:meth:`~torch_gpis.gp.kernels.StationaryKernel.mean_terms`, derivatives included.

:class:`PathwiseSample` is that evaluation, shared by :meth:`Posterior.sample_paths
<torch_gpis.gp.gpis.Posterior.sample_paths>` and the random objects of
:class:`~torch_gpis.shapes.random_shape.RandomShape`.
"""

from __future__ import annotations

import math

import torch

from torch_gpis._validation import check_floating, check_same_device_dtype
from torch_gpis.errors import ArgumentTypeError, InputDataError, ShapeError
from torch_gpis.gp.kernels import Matern52, SquaredExponential, StationaryKernel
from torch_gpis.gp.prior_mean import prior_terms
from torch_gpis.potential import Potential

# Elements of the largest (samples x queries x features) temporary made per evaluation chunk.
MAX_CHUNK_ELEMENTS = 2**22


def draw_features(
    kernel: StationaryKernel,
    shape: tuple[int, ...],
    num_features: int,
    dim: int,
    generator: torch.Generator | None = None,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random Fourier features of ``kernel`` for a batch ``shape`` of prior samples.

    Draws, in this order, the frequencies' normals, the phases, the weights and (Matérn only)
    the chi-square variables of the Student-t frequencies. Frequencies are differentiable in
    the kernel's length scale.

    Args:
        kernel: A :class:`~torch_gpis.gp.kernels.SquaredExponential` or
            :class:`~torch_gpis.gp.kernels.Matern52`; its batch shape must broadcast
            (right-aligned) against ``shape``.
        shape: Batch shape ``(...)`` of the samples.
        num_features: Number of features ``D``.
        dim: Input dimension ``d``.
        generator: Optional generator for reproducibility.
        dtype: Floating dtype (default the torch default).
        device: Device.

    Returns:
        Frequencies ``omega`` `(..., D, d)`, phases `(..., D)` and unit weights `(..., D)`.
    """
    if not isinstance(kernel, (SquaredExponential, Matern52)):
        raise ArgumentTypeError(
            f"random features need a SquaredExponential or Matern52 kernel (a known spectral "
            f"density), got {type(kernel).__name__}"
        )
    if not isinstance(num_features, int) or num_features < 1:
        raise InputDataError(f"`num_features` must be a positive int, got {num_features!r}")
    opts = {"dtype": dtype or torch.get_default_dtype(), "device": device}
    shape = tuple(shape)
    z = torch.randn(shape + (num_features, dim), generator=generator, **opts)
    phase = 2 * math.pi * torch.rand(shape + (num_features,), generator=generator, **opts)
    weight = torch.randn(shape + (num_features,), generator=generator, **opts)
    ls = kernel.hyper(z, 2)[0]
    omega = z / ls
    if isinstance(kernel, Matern52):
        # Student-t with nu = 5 degrees of freedom: N(0, I / l^2) / sqrt(chi2_5 / 5)
        chi2 = torch.randn(shape + (num_features, 5), generator=generator, **opts)
        omega = omega * torch.rsqrt(chi2.square().mean(-1, keepdim=True))
    return omega, phase, weight


def feature_terms(
    omega: torch.Tensor,
    phase: torch.Tensor,
    weight: torch.Tensor,
    x: torch.Tensor,
    order: int,
) -> list[torch.Tensor]:
    """The feature sum ``sum_j w_j cos(omega_j . x + b_j)`` and its derivatives at ``x``.

    Args:
        omega: Frequencies `(..., D, d)`.
        phase: Phases `(..., D)`.
        weight: Weights `(..., D)` (the amplitude already applied).
        x: Queries `(..., M, d)`, broadcast against the features' batch.
        order: 0 (value), 1 (and gradient) or 2 (and Hessian).

    Returns:
        ``[value (..., M)]`` plus ``grad (..., M, d)`` and ``hess (..., M, d, d)`` as asked.
    """
    # the sums over features are matmuls, so the only (..., M, D) work is the argument and its
    # cosine/sine
    arg = x @ omega.mT + phase.unsqueeze(-2)
    cos = torch.cos(arg)
    out = [(cos @ weight.unsqueeze(-1)).squeeze(-1)]
    if order >= 1:
        out.append(-(torch.sin(arg) @ (weight.unsqueeze(-1) * omega)))
    if order >= 2:
        out.append(
            -torch.einsum("...mk,...ki,...kj->...mij", cos * weight.unsqueeze(-2), omega, omega)
        )
    return out


class PathwiseSample(Potential):
    """Function samples ``m(x) + g(x) + sum_n cov(f(x), obs_n) c_n``; a :class:`Potential`.

    ``g`` is a random-feature prior sample (:func:`draw_features`) and the weights ``c`` are
    Matheron's correction ``K^-1 (y - g(X) - eps)``, split like the posterior mean's into value
    weights and gradient weights at the sites. Value, gradient and Hessian are analytic and
    differentiable in every stored tensor.

    Args:
        kernel: The prior's kernel.
        prior_mean: The prior mean: a float, a tensor (constant per batch member) or a
            :class:`Potential`.
        omega: Frequencies `(..., D, d)`.
        phase: Phases `(..., D)`.
        weight: Unit weights `(..., D)`.
        sites: Observation sites `(..., N, d)` (broadcast against the batch).
        value_weights: Correction weights of the value observations `(..., N)` or None
            (with ``grad_weights`` None too: the prior sample itself).
        grad_weights: Correction weights of the gradient observations `(..., N, d)` or None.
    """

    def __init__(
        self,
        kernel: StationaryKernel,
        prior_mean,
        omega: torch.Tensor,
        phase: torch.Tensor,
        weight: torch.Tensor,
        sites: torch.Tensor,
        value_weights: torch.Tensor | None,
        grad_weights: torch.Tensor | None = None,
    ) -> None:
        self.kernel, self.prior_mean = kernel, prior_mean
        self.omega, self.phase, self.weight = omega, phase, weight
        self.sites, self.value_weights, self.grad_weights = sites, value_weights, grad_weights

    @property
    def dim(self) -> int:
        """Input dimension ``d``."""
        return self.omega.shape[-1]

    @property
    def batch_shape(self) -> torch.Size:
        """The samples' batch (e.g. ``(n,) + posterior batch``)."""
        return self.omega.shape[:-2]

    @property
    def dtype(self) -> torch.dtype:
        """Dtype of the features and of every value."""
        return self.omega.dtype

    @property
    def device(self) -> torch.device:
        """Device of the features and of every value."""
        return self.omega.device

    def terms(self, x: torch.Tensor, order: int) -> list[torch.Tensor]:
        """``[f, grad f, hess f][: order + 1]`` at queries `(..., M, d)` (not chunked)."""
        amp = self.kernel.hyper(self.weight, 1)[1].mul(2.0 / self.weight.shape[-1]).sqrt()
        parts = feature_terms(self.omega, self.phase, amp * self.weight, x, order)
        prior = prior_terms(self.prior_mean, x, order)
        out = [p + m for p, m in zip(parts, prior, strict=True)]
        if self.value_weights is None and self.grad_weights is None:  # an unconditioned sample
            return out
        corr = self.kernel.mean_terms(x, self.sites, self.value_weights, self.grad_weights, order)
        return [o + c for o, c in zip(out, corr, strict=True)]

    def _eval(self, x: torch.Tensor, order: int) -> list[torch.Tensor]:
        check_floating("x", x)
        if x.dim() < 2 or x.shape[-1] != self.dim:
            raise ShapeError(f"`x` must have shape (..., M, {self.dim}), got {tuple(x.shape)}")
        check_same_device_dtype("x", x, "the sample's features", self.omega)
        # chunk the queries so the (..., m, D) feature temporaries stay near the cap
        width = max(self.omega.shape[-2], self.sites.shape[-2] * self.dim)
        per_query = math.prod(self.batch_shape) * width * (self.dim if order == 2 else 1)
        m = max(1, MAX_CHUNK_ELEMENTS // max(per_query, 1))
        chunks = [self.terms(x[..., i : i + m, :], order) for i in range(0, x.shape[-2], m)]
        if len(chunks) == 1:
            return chunks[0]
        return [torch.cat(p, dim=-1 - k) for k, p in enumerate(zip(*chunks, strict=True))]

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """Sample values `(..., M)` at queries `(..., M, d)`."""
        return self._eval(x, 0)[0]

    def mean_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sample values `(..., M)` and gradients `(..., M, d)`."""
        f, g = self._eval(x, 1)
        return f, g

    def mean_grad_hess(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sample values `(..., M)`, gradients `(..., M, d)` and Hessians `(..., M, d, d)`."""
        f, g, h = self._eval(x, 2)
        return f, g, h


def _noise_sample(block, shape: torch.Size, generator) -> torch.Tensor:
    """``eps ~ N(0, noise)`` over one block's rows `(S, ..., rows)` (masked rows included)."""
    opts = {"dtype": block.points.dtype, "device": block.points.device}
    nv = block.points.shape[-2]
    eps = [torch.randn(shape + (nv,), generator=generator, **opts) * block.value_noise.sqrt()]
    if block.grad_points is not None:
        z = torch.randn(shape + (nv, block.d), generator=generator, **opts)
        cov = block.grad_noise
        off = cov - torch.diag_embed(cov.diagonal(dim1=-2, dim2=-1))
        if not bool(off.detach().any()):  # isotropic or diagonal: no factorisation
            e = z * cov.diagonal(dim1=-2, dim2=-1).sqrt()
        else:  # a PSD square root (eigh: semi-definite covariances have no Cholesky factor)
            ev, vec = torch.linalg.eigh(cov)
            root = vec * ev.clamp_min(0.0).sqrt().unsqueeze(-2)
            e = (root @ z.unsqueeze(-1)).squeeze(-1)
        eps.append(e.flatten(-2))
    return torch.cat(eps, -1)


def _site_rows(omega, phase, weight, points, order: int) -> torch.Tensor:
    """The prior sample at sites in block order ``[values; gradients]`` `(S, ..., rows)`.

    Chunked over the sites so the `(S, ..., m, D)` temporaries stay near the cap however many
    observations the posterior holds.
    """
    m = max(1, MAX_CHUNK_ELEMENTS // max(1, omega.shape[:-1].numel()))
    parts = [
        feature_terms(omega, phase, weight, points[..., i : i + m, :], order)
        for i in range(0, points.shape[-2], m)
    ]
    values = torch.cat([p[0] for p in parts], -1)
    if order == 0:
        return values
    return torch.cat([values, torch.cat([p[1] for p in parts], -2).flatten(-2)], -1)


def sample_posterior_paths(
    posterior,
    n: int,
    generator: torch.Generator | None = None,
    num_features: int = 1024,
) -> PathwiseSample:
    """``n`` function samples of a :class:`~torch_gpis.gp.gpis.Posterior` (Matheron's rule).

    Reuses the posterior's Cholesky factor: one solve with ``n`` right-hand sides. Masked
    observations get zero weights, so padding does not affect the samples.

    Args:
        posterior: The posterior to sample.
        n: Number of samples, >= 1.
        generator: Optional generator for reproducibility.
        num_features: Random features per sample ``D``.

    Returns:
        A :class:`PathwiseSample` with batch shape ``(n,) + posterior.batch_shape``.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise InputDataError(f"`n` must be a positive int, got {n!r}")
    bs = posterior.batch_shape
    shape = torch.Size((n,)) + bs
    d, dtype, device = posterior.dim, posterior.dtype, posterior.device
    omega, phase, weight = draw_features(
        posterior.kernel, tuple(shape), num_features, d, generator, dtype, device
    )
    amp = posterior.kernel.hyper(weight, 1)[1].mul(2.0 / num_features).sqrt()
    rows = []
    for b in posterior.blocks:
        order = 0 if b.grad_points is None else 1
        g = _site_rows(omega, phase, amp * weight, b.points, order)
        eps = _noise_sample(b, shape, generator)
        rows.append((b.residual - g - eps) * b.row_mask)
    rhs = torch.cat(rows, -1).movedim(0, -1)  # (..., n_obs, S): S right-hand sides
    chol = posterior.chol
    alpha = chol.solve_t(chol.solve(rhs.expand(bs + rhs.shape[-2:]))).movedim(-1, 0)

    # split into value and gradient weights at the sites, as the posterior mean does
    xs, avs, ags, i = [], [], [], 0
    any_grad = any(b.grad_points is not None for b in posterior.blocks)
    for b in posterior.blocks:
        nv = b.points.shape[-2]
        xs.append(b.points.expand(bs + b.points.shape[-2:]))
        avs.append(alpha[..., i : i + nv])
        i += nv
        if b.grad_points is not None:
            ags.append(alpha[..., i : i + nv * d].unflatten(-1, (nv, d)))
            i += nv * d
        elif any_grad:
            ags.append(alpha.new_zeros(shape + (nv, d)))
    return PathwiseSample(
        posterior.kernel,
        posterior.prior_mean,
        omega,
        phase,
        weight,
        torch.cat(xs, -2),
        torch.cat(avs, -1),
        torch.cat(ags, -2) if any_grad else None,
    )


__all__ = ["PathwiseSample", "draw_features", "feature_terms", "sample_posterior_paths"]
