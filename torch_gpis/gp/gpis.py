"""The GPIS prior and its posterior: conditioning, prediction, updates, marginal likelihood.

Observations come in two kinds, stacked into one joint Gaussian (docs/model.md):

- value observations ``f(x_i) = y_i`` (surface points: ``y_i = 0``) with noise variance ``sv2_i``;
- gradient observations ``grad f(x_j) = c * n_j`` with noise covariance ``Sg_j`` `(d, d)`, where
  ``n_j`` is a unit normal and ``c = normal_scale`` is the gradient magnitude a unit normal
  implies (the potential's slope at the surface).

Block order: the observation vector is ``[all values; all gradients point-major]`` for one
``condition`` call (see :meth:`StationaryKernel.cov`); every :meth:`Posterior.update` appends its
own such block after the previous rows of the Cholesky factor. The observation noise is counted
once (the paper's ``k_G`` and its eq. (2) both add it; that is a misprint).

Batches with different numbers of observations are padded; ``mask`` marks real entries. A masked
row is replaced by an identity row of the Gram matrix with zero residual, so it has no effect and
B objects are still one batched Cholesky. Values at masked entries may be anything, NaN included.
"""

from __future__ import annotations

import math

import torch

from torch_gpis._validation import (
    as_tensor,
    broadcast_shapes,
    check_floating,
    check_mask,
    check_min_dim,
    check_normals,
    check_positive,
    check_same_device_dtype,
)
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.gp.kernels import StationaryKernel
from torch_gpis.gp.linalg import BlockCholesky, robust_cholesky, solve_lower
from torch_gpis.potential import Potential

# normals whose length differs from 1 by more than this (relative) are rejected, not normalised:
# a wrong-length normal usually means a sensor bug, and silently rescaling would hide it.
NORMAL_TOL = {torch.float64: 1e-6, torch.float32: 1e-4}

# Elements of the largest temporary (queries x observations) made per prediction chunk. The
# mean and its derivatives are memory-bound elementwise work: small chunks stay in cache. The
# variances stream the Cholesky factor once per chunk (a triangular solve): large chunks.
MEAN_CHUNK_ELEMENTS = 2**21
MAX_CHUNK_ELEMENTS = 2**26


def _prior_terms(prior_mean, x: torch.Tensor, order: int) -> list[torch.Tensor]:
    """Prior mean and its derivatives at ``x`` `(..., M, d)`: ``[m, grad m, hess m][:order+1]``.

    ``prior_mean`` is a float, a `batch_shape` tensor (constant per batch member) or a
    :class:`Potential` (a shaped prior mean, e.g. a parametric shape fitted to the data).
    """
    if isinstance(prior_mean, Potential):
        if order == 0:
            return [prior_mean.mean(x)]
        if order == 1:
            return list(prior_mean.mean_and_grad(x))
        return list(prior_mean.mean_grad_hess(x))
    if torch.is_tensor(prior_mean):
        m = prior_mean.to(device=x.device, dtype=x.dtype).reshape(prior_mean.shape + (1,))
    else:
        m = torch.tensor(float(prior_mean), device=x.device, dtype=x.dtype)
    m = m.expand(broadcast_shapes(m.shape, x.shape[:-1]))
    d = x.shape[-1]
    out = [m]
    if order >= 1:
        out.append(torch.zeros((), device=x.device, dtype=x.dtype).expand(m.shape + (d,)))
    if order >= 2:
        out.append(torch.zeros((), device=x.device, dtype=x.dtype).expand(m.shape + (d, d)))
    return out


class _Obs:
    """One validated block of observations (the rows one condition/update call adds).

    Attributes:
        xv: Value sites `(..., N, d)`; ``yv`` `(..., N)` residuals (observed minus prior mean),
            ``nv`` `(..., N)` noise variances, ``mv`` `(..., N)` bool mask.
        xg: Gradient sites `(..., N, d)` or None; ``yg`` `(..., N, d)` observed gradients,
            ``ng`` `(..., N, d, d)` noise covariances, ``mg`` `(..., N)` bool mask.
    """

    def __init__(self, xv, yv, nv, mv, xg, yg, ng, mg):
        self.xv, self.yv, self.nv, self.mv = xv, yv, nv, mv
        self.xg, self.yg, self.ng, self.mg = xg, yg, ng, mg
        # nothing masked: lets the hot paths skip multiplying n x n matrices by masks
        self.full = bool(mv.all()) and (mg is None or bool(mg.all()))

    @property
    def d(self) -> int:
        return self.xv.shape[-1]

    @property
    def row_mask(self) -> torch.Tensor:
        """`(..., Nv + d Ng)` float mask over the block's rows."""
        mv = self.mv.to(self.xv.dtype)
        if self.xg is None:
            return mv
        mg = self.mg.to(self.xv.dtype).unsqueeze(-1).expand(*self.mg.shape, self.d)
        return torch.cat([mv, mg.flatten(-2)], -1)

    @property
    def residual(self) -> torch.Tensor:
        """`(..., rows)` observed-minus-prior vector, zero at masked rows."""
        y = self.yv if self.yg is None else torch.cat([self.yv, self.yg.flatten(-2)], -1)
        return y * self.row_mask

    def add_noise(self, K: torch.Tensor) -> torch.Tensor:
        """Mask a fresh Gram block ``K`` `(..., rows, rows)` in place and add the noise once.

        Masked rows and columns become those of the identity. ``K`` must be a tensor this module
        just made (in-place edits keep autograd valid because no op saved it for backward).
        """
        if not self.full:
            m = self.row_mask
            K.mul_(m.unsqueeze(-1)).mul_(m.unsqueeze(-2))
        nv = self.xv.shape[-2]
        mv = self.mv.to(K.dtype)
        diag = K.diagonal(dim1=-2, dim2=-1)
        diag[..., :nv].add_(self.nv * mv + (1.0 - mv))
        if self.xg is not None:
            ng, d = self.xg.shape[-2], self.d
            mg = self.mg.to(K.dtype)[..., None, None]
            eye = torch.eye(d, device=K.device, dtype=K.dtype)
            blocks = self.ng * mg + (1.0 - mg) * eye  # (..., Ng, d, d)
            Kgg = K[..., nv:, nv:].unflatten(-2, (ng, d)).unflatten(-1, (ng, d))
            Kgg.diagonal(dim1=-4, dim2=-2).add_(blocks.movedim(-3, -1))  # (..., d, d, Ng) view
        return K


class Posterior(Potential):
    """The GP posterior over the implicit shape potential ``f``; a :class:`Potential`.

    Produced by :meth:`GPIS.condition`; extend it with :meth:`update`. Batch shape is the
    broadcast of the observations' and the kernel hyperparameters' leading dimensions.
    """

    def __init__(
        self,
        kernel: StationaryKernel,
        prior_mean,
        blocks: list[_Obs],
        chol: BlockCholesky,
        whitened: torch.Tensor | None = None,
    ):
        self.kernel = kernel
        self.prior_mean = prior_mean
        self.blocks = blocks
        self.chol = chol
        self.dim = blocks[0].d
        y = torch.cat([b.residual for b in blocks], -1)
        y = y.expand(chol.batch_shape + (chol.n,))
        self._y = y
        # whitened residual w = L^-1 y (an update extends it in O(n k)); alpha = L^-T w
        if whitened is None:
            whitened = chol.solve(y.unsqueeze(-1)).squeeze(-1)
        self._w = whitened
        self.alpha = chol.solve_t(whitened.unsqueeze(-1)).squeeze(-1)
        self._split_alpha()

    # ------------------------------------------------------------------------------------
    # bookkeeping
    def _split_alpha(self) -> None:
        """Sites with their value and gradient weights, merged into one term for the mean.

        One merged term (rather than one per update block) keeps the number of kernel calls per
        query chunk at one: after many small updates the per-call overhead would dominate.
        Blocks without gradient observations get zero gradient weights.
        """
        xs, avs, ags = [], [], []
        i = 0
        bs = self.batch_shape
        any_grad = any(b.xg is not None for b in self.blocks)
        for b in self.blocks:
            nv = b.xv.shape[-2]
            xs.append(b.xv.expand(bs + b.xv.shape[-2:]))
            avs.append(self.alpha[..., i : i + nv])
            i += nv
            if b.xg is not None:  # gradient sites are the value sites (see _make_obs)
                ng = b.xg.shape[-2] * b.d
                ags.append(self.alpha[..., i : i + ng].unflatten(-1, (b.xg.shape[-2], b.d)))
                i += ng
            elif any_grad:
                ags.append(self.alpha.new_zeros(bs + (nv, b.d)))
        ag = (ags[0] if len(ags) == 1 else torch.cat(ags, -2)) if any_grad else None
        if len(xs) == 1:
            self._term = (xs[0], avs[0], ag)
        else:
            self._term = (torch.cat(xs, -2), torch.cat(avs, -1), ag)

    @property
    def batch_shape(self) -> torch.Size:
        """Leading (batch) dimensions of the posterior."""
        return self.chol.batch_shape

    @property
    def num_observations(self) -> torch.Tensor:
        """Number of scalar observations actually used (masked rows excluded), `batch_shape`."""
        return torch.cat([b.row_mask for b in self.blocks], -1).expand(self._y.shape).sum(-1)

    def _check_query(self, x: torch.Tensor) -> None:
        check_floating("x", x)
        check_min_dim("x", x, 2, "(..., M, d)")
        if x.shape[-1] != self.dim:
            raise ShapeError(f"`x` must have shape (..., M, {self.dim}), got {tuple(x.shape)}")
        check_same_device_dtype("x", x, "the posterior's points", self.blocks[0].xv)
        if not bool(torch.isfinite(x).all()):
            raise InputDataError("`x` holds NaN or inf")

    def _chunks(self, x: torch.Tensor, per_query: int, budget: int = MAX_CHUNK_ELEMENTS):
        M = x.shape[-2]
        n = self.chol.n * per_query * max(1, math.prod(self.batch_shape))
        step = max(1, budget // max(n, 1))
        for s in range(0, M, step):
            yield x[..., s : s + step, :]

    # ------------------------------------------------------------------------------------
    # mean and its derivatives (contracted blocks, O(M N d^2) memory)
    def _mean_terms(self, x: torch.Tensor, order: int) -> list[torch.Tensor]:
        self._check_query(x)
        outs = []
        # orders 0/1 form only (..., m, n) pairwise temporaries; the Hessian (..., m, n, d)
        per_query = 1 if order < 2 else 4 * self.dim * self.dim
        for xc in self._chunks(x, per_query, MEAN_CHUNK_ELEMENTS):
            data = self.kernel.mean_terms(xc, *self._term, order)
            prior = _prior_terms(self.prior_mean, xc, order)
            outs.append([a + p for a, p in zip(data, prior, strict=True)])
        return [torch.cat([o[k] for o in outs], -1 if k == 0 else -1 - k) for k in range(order + 1)]

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """Posterior mean ``f(x)`` `(..., M)` at queries `(..., M, d)`."""
        return self._mean_terms(x, 0)[0]

    def mean_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean `(..., M)` and its gradient `(..., M, d)`."""
        f, g = self._mean_terms(x, 1)
        return f, g

    def mean_grad_hess(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Mean `(..., M)`, gradient `(..., M, d)` and Hessian `(..., M, d, d)` (analytic)."""
        f, g, h = self._mean_terms(x, 2)
        return f, g, h

    # ------------------------------------------------------------------------------------
    # variances
    def _cross(self, xv: torch.Tensor | None, xg: torch.Tensor | None) -> torch.Tensor:
        """cov(query observations, training rows) `(..., rows_q, n)` in factor order, masked."""
        ks = [
            k if b.full else k * b.row_mask.unsqueeze(-2)
            for b, k in ((b, self.kernel.cov(xv, xg, b.xv, b.xg)) for b in self.blocks)
        ]
        return torch.cat(ks, -1) if len(ks) > 1 else ks[0]

    def _explained(self, k: torch.Tensor) -> torch.Tensor:
        """``k L^-T`` for ``k`` `(..., R, n)`: rows of ``(L^-1 k^T)^T``."""
        return self.chol.solve_rows(k)

    def variance(self, x: torch.Tensor) -> torch.Tensor:
        """Posterior variance of ``f(x)`` `(..., M)` (clamped at 0 against round-off)."""
        return self.mean_and_variance(x)[1]

    def mean_and_variance(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and variance `(..., M)` sharing one cross-covariance."""
        self._check_query(x)
        fs, vs = [], []
        prior = self.kernel.prior_variance(x)
        prior = prior.reshape(prior.shape + (1,))
        for xc in self._chunks(x, 2):
            k = self._cross(xc, None)  # (..., M, n)
            fs.append(
                (k * self.alpha.unsqueeze(-2)).sum(-1) + _prior_terms(self.prior_mean, xc, 0)[0]
            )
            v = self._explained(k)
            vs.append((prior - v.square().sum(-1)).clamp_min(0.0))
        return torch.cat(fs, -1), torch.cat(vs, -1)

    def grad_covariance(self, x: torch.Tensor) -> torch.Tensor:
        """Posterior covariance of ``grad f(x)`` `(..., M, d, d)` (per query point)."""
        self._check_query(x)
        d = self.dim
        out = []
        gvar = self.kernel.prior_grad_variance(x)
        eye = torch.eye(d, device=x.device, dtype=x.dtype)
        for xc in self._chunks(x, 2 * d):
            w = self._explained(self._cross(None, xc)).unflatten(-2, (xc.shape[-2], d))
            out.append(gvar[..., None, None, None] * eye - w @ w.mT)
        return torch.cat(out, -3)

    def grad_variance(self, x: torch.Tensor) -> torch.Tensor:
        """Posterior variance of each gradient component `(..., M, d)` (clamped at 0)."""
        return self.grad_covariance(x).diagonal(dim1=-2, dim2=-1).clamp_min(0.0)

    # ------------------------------------------------------------------------------------
    # learning
    def log_marginal_likelihood(self) -> torch.Tensor:
        """``log p(y | X, theta)`` of the observations used, `batch_shape` (masked rows excluded).

        Differentiable with respect to points, normals, noise and kernel hyperparameters.
        """
        fit = -0.5 * self._w.square().sum(-1)
        logdet = self.chol.logdet_half()
        return fit - logdet - 0.5 * self.num_observations * math.log(2 * math.pi)

    # ------------------------------------------------------------------------------------
    # incremental update
    def update(
        self, points: torch.Tensor, normals: torch.Tensor | None = None, **kwargs
    ) -> Posterior:
        """A new posterior with more observations, by extending the Cholesky factor.

        Costs ``O(n^2 k)`` for ``k`` new rows (one triangular solve with ``k`` right-hand sides
        and a ``k x k`` factorisation) instead of refactoring the ``(n + k)`` Gram matrix. The
        result equals :meth:`GPIS.condition` on all observations (same block order).

        Args:
            points: New points `(..., K, d)`.
            normals: New normals `(..., K, d)` or None.
            **kwargs: Same keywords as :meth:`GPIS.condition` (noise, masks, values, scale).

        Returns:
            The updated :class:`Posterior`; ``self`` is unchanged.
        """
        blk = _make_obs(points, normals, prior_mean=self.prior_mean, **kwargs)
        if blk.d != self.dim:
            raise ShapeError(f"`points` must have d={self.dim}, got shape {tuple(points.shape)}")
        check_same_device_dtype("points", points, "the posterior's points", self.blocks[0].xv)
        m_new = blk.row_mask
        K12 = self._cross(blk.xv, blk.xg)  # (..., k, n)
        if not blk.full:
            K12 = K12 * m_new.unsqueeze(-1)
        K22 = blk.add_noise(self.kernel.cov(blk.xv, blk.xg, blk.xv, blk.xg))
        L21 = self.chol.solve(K12.mT).mT  # (..., k, n): O(n^2 k)
        S = K22 - L21 @ L21.mT
        L22 = robust_cholesky(0.5 * (S + S.mT), name="update's Schur complement")
        batch = broadcast_shapes(L21.shape[:-2], L22.shape[:-2])
        L21 = L21.expand(batch + L21.shape[-2:])
        L22 = L22.expand(batch + L22.shape[-2:])
        chol = self.chol.extend(torch.cat([L21, L22], -1))
        y2 = blk.residual.expand(batch + blk.residual.shape[-1:])
        w_old = self._w.expand(batch + self._w.shape[-1:])
        w2 = solve_lower(L22, (y2 - (L21 @ w_old.unsqueeze(-1)).squeeze(-1)).unsqueeze(-1))
        whitened = torch.cat([w_old, w2.squeeze(-1)], -1)
        return Posterior(self.kernel, self.prior_mean, self.blocks + [blk], chol, whitened)


def _noise(name: str, value, shape: torch.Size, like: torch.Tensor) -> torch.Tensor:
    t = as_tensor(name, value, like)
    if not bool(torch.isfinite(t).all()) or bool((t < 0).any()):
        raise InputDataError(f"`{name}` must be finite and >= 0, got {value}")
    try:
        return torch.broadcast_to(t, shape)
    except RuntimeError as exc:
        raise ShapeError(
            f"`{name}` of shape {tuple(t.shape)} does not broadcast to {tuple(shape)}"
        ) from exc


def _make_obs(
    points: torch.Tensor,
    normals: torch.Tensor | None = None,
    point_noise=1e-4,
    normal_noise=1e-3,
    mask: torch.Tensor | None = None,
    normal_mask: torch.Tensor | None = None,
    values: torch.Tensor | None = None,
    normal_scale=1.0,
    prior_mean=1.0,
) -> _Obs:
    """Validate one block of observations (see :meth:`GPIS.condition` for the arguments)."""
    check_floating("points", points)
    check_min_dim("points", points, 2, "(..., N, d)")
    N, d = points.shape[-2], points.shape[-1]
    if N == 0:
        raise ShapeError("`points` is empty: give at least one observation (N >= 1)")
    if d == 0:
        raise ShapeError(f"`points` must have d >= 1, got shape {tuple(points.shape)}")
    lead = points.shape[:-1]
    m = check_mask("mask", mask, lead, points)
    mk = m.unsqueeze(-1)
    if not bool(torch.isfinite(points).logical_or(~mk).all()):
        raise InputDataError("`points` holds NaN or inf at unmasked entries")
    xv = torch.where(mk, points, torch.zeros((), dtype=points.dtype, device=points.device))
    if isinstance(prior_mean, Potential) and getattr(prior_mean, "dim", d) != d:
        raise ShapeError(f"`prior_mean` is a {prior_mean.dim}-D potential but points have d={d}")
    prior = _prior_terms(prior_mean, xv, 0 if normals is None else 1)
    mu = prior[0]
    if values is None:
        yv = torch.zeros(lead, dtype=points.dtype, device=points.device) - mu
    else:
        check_floating("values", values)
        check_same_device_dtype("values", values, "points", points)
        if values.shape != lead:
            raise ShapeError(f"`values` must have shape {tuple(lead)}, got {tuple(values.shape)}")
        if not bool(torch.isfinite(values).logical_or(~m).all()):
            raise InputDataError("`values` holds NaN or inf at unmasked entries")
        yv = torch.where(m, values, torch.zeros((), dtype=values.dtype, device=values.device)) - mu
    nv = _noise("point_noise", point_noise, lead, points)
    if normals is None:
        if normal_mask is not None:
            raise ShapeError("`normal_mask` given without `normals`")
        return _Obs(xv, yv, nv, m, None, None, None, None)

    check_normals(normals, points)
    mg = check_mask("normal_mask", normal_mask, lead, points) & m
    mgk = mg.unsqueeze(-1)
    if not bool(torch.isfinite(normals).logical_or(~mgk).all()):
        raise InputDataError("`normals` holds NaN or inf at unmasked entries")
    n = torch.where(
        mgk, normals, torch.ones((), dtype=normals.dtype, device=normals.device) / d**0.5
    )
    length = n.detach().norm(dim=-1)
    tol = NORMAL_TOL.get(n.dtype, 1e-3)
    bad = ((length - 1.0).abs() > tol) & mg
    if bool(bad.any()):
        worst = float(length[bad][0])
        raise InputDataError(
            f"`normals` must be unit length (|n| - 1 within {tol:g}); {int(bad.sum())} are not "
            f"(e.g. |n| = {worst:.4g}). Normalise them first: n / n.norm(dim=-1, keepdim=True)"
        )
    scale = as_tensor("normal_scale", normal_scale, points)
    check_positive("normal_scale", scale.detach())
    scale = scale.reshape(scale.shape + (1, 1))
    yg = torch.where(mgk, n * scale - prior[1], torch.zeros((), dtype=n.dtype, device=n.device))
    nn = as_tensor("normal_noise", normal_noise, points)
    # full covariances are recognised by a trailing (N or 1, d, d); anything else is one variance
    # per normal (times I) broadcast to (..., N)
    if nn.dim() >= 3 and nn.shape[-2:] == (d, d) and nn.shape[-3] in (1, N):
        if not bool(torch.isfinite(nn).all()):
            raise InputDataError("`normal_noise` holds NaN or inf")
        if not torch.allclose(nn, nn.mT):
            raise InputDataError("`normal_noise` matrices must be symmetric")
        ev = torch.linalg.eigvalsh(nn.detach())
        if bool((ev < -1e-12 * ev.abs().amax(-1, keepdim=True).clamp_min(1.0)).any()):
            raise InputDataError("`normal_noise` matrices must be positive semi-definite")
        ng = torch.broadcast_to(nn, lead + (d, d))
    else:
        ng = _noise("normal_noise", nn, lead, points)[..., None, None] * torch.eye(
            d, dtype=points.dtype, device=points.device
        )
    return _Obs(xv, yv, nv, m, xv, yg, ng, mg)


class GPIS:
    """Gaussian process implicit surface prior ``f ~ GP(prior_mean, kernel)``.

    Args:
        kernel: A :class:`~torch_gpis.gp.kernels.StationaryKernel`.
        prior_mean: The bias far from any object (1 by convention), a float or `batch_shape`;
            or a :class:`~torch_gpis.potential.Potential` used as a shaped prior mean (e.g. a
            parametric shape fitted to the data, which keeps the interior of objects larger
            than the length scale negative: the GP then only models the residual).
    """

    def __init__(
        self, kernel: StationaryKernel, prior_mean: float | torch.Tensor | Potential = 1.0
    ):
        if not isinstance(kernel, StationaryKernel):
            raise TypeError(f"`kernel` must be a StationaryKernel, got {type(kernel)!r}")
        if not isinstance(prior_mean, Potential):
            pm = prior_mean.detach() if torch.is_tensor(prior_mean) else torch.as_tensor(prior_mean)
            if not bool(torch.isfinite(pm).all()):
                raise InputDataError(f"`prior_mean` must be finite, got {prior_mean}")
        self.kernel = kernel
        self.prior_mean = prior_mean

    def __repr__(self) -> str:
        return f"GPIS({self.kernel!r}, prior_mean={self.prior_mean})"

    def condition(
        self,
        points: torch.Tensor,
        normals: torch.Tensor | None = None,
        point_noise: float | torch.Tensor = 1e-4,
        normal_noise: float | torch.Tensor = 1e-3,
        mask: torch.Tensor | None = None,
        normal_mask: torch.Tensor | None = None,
        values: torch.Tensor | None = None,
        normal_scale: float | torch.Tensor = 1.0,
    ) -> Posterior:
        """Condition on surface points (value observations) and optional normals (gradients).

        Args:
            points: Observation sites `(..., N, d)`, N >= 1.
            normals: Unit outward normals `(..., N, d)` observed as ``grad f = normal_scale * n``,
                or None for points only. Non-unit normals are rejected (not normalised).
            point_noise: Value-noise variance: a float or `(..., N)`.
            normal_noise: Gradient-noise covariance: a float (times I), `(..., N)` (times I) or
                full `(..., N, d, d)`.
            mask: `(..., N)` bool, True where the observation is real (padding is False).
            normal_mask: `(..., N)` bool, True where the point's normal is observed; default all.
            values: Observed values `(..., N)`; default 0 (surface points). Use it for interior
                (negative) or off-surface (positive) pseudo-observations.
            normal_scale: Gradient magnitude a unit normal implies, float or `batch_shape`.

        Returns:
            The :class:`Posterior`.
        """
        blk = _make_obs(
            points,
            normals,
            point_noise,
            normal_noise,
            mask,
            normal_mask,
            values,
            normal_scale,
            self.prior_mean,
        )
        K = blk.add_noise(self.kernel.cov(blk.xv, blk.xg, blk.xv, blk.xg))
        L = robust_cholesky(K, name="Gram matrix")
        return Posterior(self.kernel, self.prior_mean, [blk], BlockCholesky([L]))
