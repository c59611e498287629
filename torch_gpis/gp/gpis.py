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
from torch import nn

from torch_gpis._validation import (
    as_tensor,
    broadcast_arg,
    broadcast_shapes,
    check_floating,
    check_mask,
    check_min_dim,
    check_normals,
    check_positive,
    check_same_device_dtype,
)
from torch_gpis.errors import ArgumentTypeError, DeviceDtypeError, InputDataError, ShapeError
from torch_gpis.gp.kernels import StationaryKernel
from torch_gpis.gp.linalg import BlockCholesky, robust_cholesky, solve_lower
from torch_gpis.gp.pathwise import sample_posterior_paths
from torch_gpis.gp.prior_mean import EllipsoidMean, prior_terms
from torch_gpis.potential import Potential

# normals whose length differs from 1 by more than this (relative) are rejected, not normalised:
# a wrong-length normal usually means a sensor bug, and silently rescaling would hide it.
NORMAL_TOL = {torch.float64: 1e-6, torch.float32: 1e-4}

# Elements of the largest temporary (queries x observations) made per prediction chunk. The
# mean and its derivatives are memory-bound elementwise work: small chunks stay in cache. The
# variances stream the Cholesky factor once per chunk (a triangular solve): large chunks.
MEAN_CHUNK_ELEMENTS = 2**21
MAX_CHUNK_ELEMENTS = 2**26


def _move_prior(prior_mean, device, dtype):
    """A prior mean (float, tensor or Potential) on another device/dtype."""
    if isinstance(prior_mean, Potential):
        return prior_mean.to(device=device, dtype=dtype)
    if torch.is_tensor(prior_mean):
        return prior_mean.to(device=device, dtype=dtype)
    return prior_mean


def _prior_state(prior_mean) -> dict:
    if isinstance(prior_mean, EllipsoidMean):
        names = ("center", "shape", "radius", "tau")
        state = {k: getattr(prior_mean, k).detach() for k in names}
        return {"kind": "ellipsoid", "unit_slope": prior_mean.unit_slope, **state}
    if isinstance(prior_mean, Potential):
        raise ArgumentTypeError(
            f"a {type(prior_mean).__name__} prior mean has no state_dict form; save the "
            "posterior itself: torch.save(posterior, f), torch.load(f, weights_only=False)"
        )
    value = prior_mean.detach() if torch.is_tensor(prior_mean) else float(prior_mean)
    return {"kind": "constant", "value": value}


def _prior_from_state(state: dict):
    if state["kind"] == "ellipsoid":
        return EllipsoidMean(state["center"], state["shape"], state["radius"], state["tau"],
                             unit_slope=state.get("unit_slope", False))  # fmt: skip
    return state["value"]


def _kernel_class(name: str) -> type[StationaryKernel]:
    """The :class:`StationaryKernel` subclass called ``name`` (user subclasses included)."""
    todo, seen = [StationaryKernel], {}
    while todo:
        for sub in todo.pop().__subclasses__():
            seen[sub.__name__] = sub
            todo.append(sub)
    if name not in seen:
        raise InputDataError(f"unknown kernel class {name!r}; import its module before loading")
    return seen[name]


def _restore_raw(kernel: StationaryKernel, values: dict, raw: dict) -> None:
    """Put back the stored raw hyperparameters that map to the stored values exactly.

    A value's round trip through its constraint (``transform(inverse(v))``) may move it by an
    ulp; the saved raw tensor gives back the original bit for bit whenever the rebuilt kernel's
    constraint (the default) is the one it was saved under, which the exact match checks.
    """
    params = dict(kernel.named_parameters())
    for name, r in raw.items():
        hyper = name.removeprefix("raw_")
        con = getattr(kernel, f"{hyper}_constraint", None)
        if name in params and con is not None and hyper in values:
            if r.shape == params[name].shape and torch.equal(con.transform(r), values[hyper]):
                params[name].data = r.clone()


class _ObservationBlock:
    """One validated block of observations (the rows one condition/update call adds).

    Attributes:
        points: Observation sites `(..., N, d)` (zeros at masked entries).
        value_residual: Observed value minus prior mean `(..., N)`.
        value_noise: Value-noise variances `(..., N)`.
        value_mask: `(..., N)` bool, True for real value observations.
        grad_points: Gradient-observation sites `(..., N, d)` (the same tensor as ``points``)
            or None when the block has no normals.
        grad_residual: Observed gradient (``normal_scale * n``) minus the prior mean's gradient
            `(..., N, d)` or None.
        grad_noise: Gradient-noise covariances `(..., N, d, d)` or None.
        grad_mask: `(..., N)` bool, True for real gradient observations, or None.
    """

    FIELDS = (
        "points",
        "value_residual",
        "value_noise",
        "value_mask",
        "grad_points",
        "grad_residual",
        "grad_noise",
        "grad_mask",
    )

    def __init__(
        self,
        points: torch.Tensor,
        value_residual: torch.Tensor,
        value_noise: torch.Tensor,
        value_mask: torch.Tensor,
        grad_points: torch.Tensor | None = None,
        grad_residual: torch.Tensor | None = None,
        grad_noise: torch.Tensor | None = None,
        grad_mask: torch.Tensor | None = None,
    ):
        self.points, self.value_residual = points, value_residual
        self.value_noise, self.value_mask = value_noise, value_mask
        self.grad_points, self.grad_residual = grad_points, grad_residual
        self.grad_noise, self.grad_mask = grad_noise, grad_mask
        # nothing masked: lets the hot paths skip multiplying n x n matrices by masks
        self.full = bool(value_mask.all()) and (grad_mask is None or bool(grad_mask.all()))

    def state(self) -> dict[str, torch.Tensor]:
        """The block's tensors by field name (None fields left out)."""
        return {k: getattr(self, k) for k in self.FIELDS if getattr(self, k) is not None}

    @classmethod
    def from_state(cls, state: dict[str, torch.Tensor]) -> _ObservationBlock:
        """Inverse of :meth:`state`; the gradient sites are the value sites again."""
        kw = {k: state.get(k) for k in cls.FIELDS if k != "grad_points"}
        if state.get("grad_residual") is not None:
            kw["grad_points"] = kw["points"]
        return cls(**kw)

    def to(self, device=None, dtype=None) -> _ObservationBlock:
        """The block on another device/dtype (masks stay bool)."""
        state = {
            k: v.to(device=device, dtype=dtype if v.is_floating_point() else None)
            for k, v in self.state().items()
        }
        return self.from_state(state)

    @property
    def d(self) -> int:
        return self.points.shape[-1]

    @property
    def row_mask(self) -> torch.Tensor:
        """`(..., Nv + d Ng)` float mask over the block's rows."""
        mv = self.value_mask.to(self.points.dtype)
        if self.grad_points is None:
            return mv
        mg = self.grad_mask.to(self.points.dtype).unsqueeze(-1)
        return torch.cat([mv, mg.expand(*self.grad_mask.shape, self.d).flatten(-2)], -1)

    @property
    def residual(self) -> torch.Tensor:
        """`(..., rows)` observed-minus-prior vector, zero at masked rows."""
        y = self.value_residual
        if self.grad_residual is not None:
            y = torch.cat([y, self.grad_residual.flatten(-2)], -1)
        return y * self.row_mask

    def add_noise(self, K: torch.Tensor) -> torch.Tensor:
        """Mask a fresh Gram block ``K`` `(..., rows, rows)` in place and add the noise once.

        Masked rows and columns become those of the identity. ``K`` must be a tensor this module
        just made (in-place edits keep autograd valid because no op saved it for backward).
        """
        if not self.full:
            m = self.row_mask
            K.mul_(m.unsqueeze(-1)).mul_(m.unsqueeze(-2))
        nv = self.points.shape[-2]
        mv = self.value_mask.to(K.dtype)
        diag = K.diagonal(dim1=-2, dim2=-1)
        diag[..., :nv].add_(self.value_noise * mv + (1.0 - mv))
        if self.grad_points is not None:
            ng, d = self.grad_points.shape[-2], self.d
            mg = self.grad_mask.to(K.dtype)[..., None, None]
            eye = torch.eye(d, device=K.device, dtype=K.dtype)
            blocks = self.grad_noise * mg + (1.0 - mg) * eye  # (..., Ng, d, d)
            Kgg = K[..., nv:, nv:].unflatten(-2, (ng, d)).unflatten(-1, (ng, d))
            Kgg.diagonal(dim1=-4, dim2=-2).add_(blocks.movedim(-3, -1))  # (..., d, d, Ng) view
        return K


class Posterior(Potential):
    """The GP posterior over the implicit shape potential ``f``; a :class:`Potential`.

    Produced by :meth:`GPIS.condition`; extend it with :meth:`update`. Batch shape is the
    broadcast of the observations' and the kernel hyperparameters' leading dimensions. A
    posterior is immutable: :meth:`update` and :meth:`to` return new ones. It shares its kernel
    module with the :class:`GPIS` that made it (do not train that kernel in place afterwards).

    Saving: ``torch.save(post.state_dict(), f)`` and
    ``Posterior.from_state_dict(torch.load(f))`` (plain tensors, loads with the default
    ``weights_only=True``), or ``torch.save(post, f)`` and ``torch.load(f, weights_only=False)``
    (pickles the objects, needed for a prior mean other than a constant or an
    :class:`~torch_gpis.gp.prior_mean.EllipsoidMean`).
    """

    def __init__(
        self,
        kernel: StationaryKernel,
        prior_mean,
        blocks: list[_ObservationBlock],
        chol: BlockCholesky,
        whitened: torch.Tensor | None = None,
    ):
        self.kernel = kernel
        self.prior_mean = prior_mean
        self.blocks = blocks
        self.chol = chol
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
        any_grad = any(b.grad_points is not None for b in self.blocks)
        for b in self.blocks:
            nv = b.points.shape[-2]
            xs.append(b.points.expand(bs + b.points.shape[-2:]))
            avs.append(self.alpha[..., i : i + nv])
            i += nv
            if b.grad_points is not None:  # gradient sites are the value sites (see _make_obs)
                ng = b.grad_points.shape[-2] * b.d
                ags.append(
                    self.alpha[..., i : i + ng].unflatten(-1, (b.grad_points.shape[-2], b.d))
                )
                i += ng
            elif any_grad:
                ags.append(self.alpha.new_zeros(bs + (nv, b.d)))
        ag = (ags[0] if len(ags) == 1 else torch.cat(ags, -2)) if any_grad else None
        if len(xs) == 1:
            self._term = (xs[0], avs[0], ag)
        else:
            self._term = (torch.cat(xs, -2), torch.cat(avs, -1), ag)

    @property
    def dim(self) -> int:
        """Input dimension ``d``."""
        return self.blocks[0].d

    @property
    def batch_shape(self) -> torch.Size:
        """Leading (batch) dimensions of the posterior."""
        return self.chol.batch_shape

    @property
    def dtype(self) -> torch.dtype:
        """Dtype of the observations, the factor and every prediction."""
        return self._w.dtype

    @property
    def device(self) -> torch.device:
        """Device of the observations, the factor and every prediction."""
        return self._w.device

    # ------------------------------------------------------------------------------------
    # moving and saving
    def to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> Posterior:
        """The same posterior on another device and/or floating dtype (``self`` is unchanged).

        The factor and the whitened residual are moved, not recomputed, so predictions agree
        with the original up to the new dtype's round-off.
        """
        if dtype is not None and not dtype.is_floating_point:
            raise DeviceDtypeError(f"`dtype` must be a floating dtype, got {dtype}")
        return Posterior(
            self.kernel.copy_to(device=device, dtype=dtype),
            _move_prior(self.prior_mean, device, dtype),
            [b.to(device, dtype) for b in self.blocks],
            BlockCholesky([r.to(device=device, dtype=dtype) for r in self.chol.rows]),
            self._w.to(device=device, dtype=dtype),
        )

    def state_dict(self) -> dict:
        """Everything needed to rebuild the posterior, as plain tensors, numbers and strings.

        Kernel constraints are not stored (they matter for fitting, not for prediction); the
        prior mean must be a constant or an :class:`~torch_gpis.gp.prior_mean.EllipsoidMean`.
        """
        raw = {k: v.detach() for k, v in self.kernel.named_parameters() if k.startswith("raw_")}
        return {
            "kernel": {"class": type(self.kernel).__name__, **self.kernel.hyper_state()},
            "kernel_raw": raw,
            "prior_mean": _prior_state(self.prior_mean),
            "blocks": [{k: v.detach() for k, v in b.state().items()} for b in self.blocks],
            "chol": [r.detach() for r in self.chol.rows],
            "whitened": self._w.detach(),
        }

    @classmethod
    def from_state_dict(cls, state: dict) -> Posterior:
        """Rebuild a posterior from :meth:`state_dict` (predicts exactly what the original did)."""
        spec = state["kernel"]
        kernel = _kernel_class(spec["class"])(**{k: v for k, v in spec.items() if k != "class"})
        _restore_raw(kernel, spec, state.get("kernel_raw", {}))
        return cls(
            kernel,
            _prior_from_state(state["prior_mean"]),
            [_ObservationBlock.from_state(b) for b in state["blocks"]],
            BlockCholesky(list(state["chol"])),
            state["whitened"],
        )

    @property
    def num_observations(self) -> torch.Tensor:
        """Number of scalar observations actually used (masked rows excluded), `batch_shape`."""
        return torch.cat([b.row_mask for b in self.blocks], -1).expand(self._y.shape).sum(-1)

    def _check_query(self, x: torch.Tensor) -> None:
        check_floating("x", x)
        check_min_dim("x", x, 2, "(..., M, d)")
        if x.shape[-1] != self.dim:
            raise ShapeError(f"`x` must have shape (..., M, {self.dim}), got {tuple(x.shape)}")
        check_same_device_dtype("x", x, "the posterior's points", self.blocks[0].points)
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
            prior = prior_terms(self.prior_mean, xc, order)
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
    def _cross(
        self, value_points: torch.Tensor | None, grad_points: torch.Tensor | None
    ) -> torch.Tensor:
        """cov(query observations, training rows) `(..., rows_q, n)` in factor order, masked."""
        ks = [
            k if b.full else k * b.row_mask.unsqueeze(-2)
            for b, k in (
                (b, self.kernel.cov(value_points, grad_points, b.points, b.grad_points))
                for b in self.blocks
            )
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
                (k * self.alpha.unsqueeze(-2)).sum(-1) + prior_terms(self.prior_mean, xc, 0)[0]
            )
            v = self._explained(k)
            vs.append((prior - v.square().sum(-1)).clamp_min(0.0))
        return torch.cat(fs, -1), torch.cat(vs, -1)

    def covariance(self, x: torch.Tensor) -> torch.Tensor:
        """Joint posterior covariance of ``f`` at the queries `(..., M, M)` (not chunked).

        ``k(x, x) - k(x, X) (K + noise)^-1 k(X, x)``, the matrix :meth:`variance` is the
        diagonal of (up to round-off), symmetric positive semi-definite.
        """
        self._check_query(x)
        v = self._explained(self._cross(x, None))  # (..., M, n)
        return self.kernel(x, x) - v @ v.mT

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
    # function samples
    def sample_paths(
        self, n: int, generator: torch.Generator | None = None, num_features: int = 1024
    ) -> Potential:
        """``n`` function samples of the posterior by pathwise conditioning (Matheron's rule).

        Each sample is a random-Fourier-feature prior sample corrected through this posterior's
        Cholesky factor, with observation noise sampled too (see
        :func:`~torch_gpis.gp.pathwise.sample_posterior_paths`); a
        :class:`~torch_gpis.gp.pathwise.PathwiseSample` with values, gradients and Hessians,
        differentiable like the posterior mean.

        Args:
            n: Number of samples, >= 1.
            generator: Optional generator for reproducibility.
            num_features: Random features per sample (more: closer to the exact GP).

        Returns:
            A :class:`~torch_gpis.potential.Potential` of batch shape ``(n,) + batch_shape``.
        """
        return sample_posterior_paths(self, n, generator, num_features)

    # ------------------------------------------------------------------------------------
    # learning
    def log_marginal_likelihood(self) -> torch.Tensor:
        """``log p(y | X, theta)`` of the observations used, `batch_shape` (masked rows excluded).

        Differentiable with respect to points, normals, noise and kernel hyperparameters.
        """
        fit = -0.5 * self._w.square().sum(-1)
        logdet = self.chol.logdet_half()
        return fit - logdet - 0.5 * self.num_observations * math.log(2 * math.pi)

    def loo_log_predictive(self) -> torch.Tensor:
        """Sum of the leave-one-out log predictive densities of the rows used, `batch_shape`.

        Row ``i`` held out is predicted ``N(y_i - a_i / q_i, 1 / q_i)`` from the others, with
        ``a = K^-1 y`` and ``q_i = (K^-1)_ii`` (Rasmussen & Williams, Sec. 5.4.2; GPyTorch's
        ``LeaveOneOutPseudoLikelihood``). One inverse of the factor: ``O(n^3)``, so meant for
        the fitter's subsets. Differentiable like :meth:`log_marginal_likelihood`.
        """
        n = self.chol.n
        eye = torch.eye(n, dtype=self.dtype, device=self.device)
        inv = self.chol.solve(eye.expand(self.chol.batch_shape + (n, n)))  # L^-1
        q = inv.square().sum(-2)  # diag of K^-1 = L^-T L^-1
        rows = torch.cat([b.row_mask for b in self.blocks], -1).expand(self._y.shape)
        log_p = 0.5 * q.log() - 0.5 * self.alpha.square() / q - 0.5 * math.log(2 * math.pi)
        return (log_p * rows).sum(-1)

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
        check_same_device_dtype("points", points, "the posterior's points", self.blocks[0].points)
        m_new = blk.row_mask
        K12 = self._cross(blk.points, blk.grad_points)  # (..., k, n)
        if not blk.full:
            K12 = K12 * m_new.unsqueeze(-1)
        K22 = blk.add_noise(
            self.kernel.cov(blk.points, blk.grad_points, blk.points, blk.grad_points)
        )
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
    return broadcast_arg(name, t, shape)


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
) -> _ObservationBlock:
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
    sites = torch.where(mk, points, torch.zeros((), dtype=points.dtype, device=points.device))
    if isinstance(prior_mean, Potential) and prior_mean.dim != d:
        raise ShapeError(f"`prior_mean` is a {prior_mean.dim}-D potential but points have d={d}")
    prior = prior_terms(prior_mean, sites, 0 if normals is None else 1)
    mu = prior[0]
    if values is None:
        value_residual = torch.zeros(lead, dtype=points.dtype, device=points.device) - mu
    else:
        check_floating("values", values)
        check_same_device_dtype("values", values, "points", points)
        if values.shape != lead:
            raise ShapeError(f"`values` must have shape {tuple(lead)}, got {tuple(values.shape)}")
        if not bool(torch.isfinite(values).logical_or(~m).all()):
            raise InputDataError("`values` holds NaN or inf at unmasked entries")
        value_residual = (
            torch.where(m, values, torch.zeros((), dtype=values.dtype, device=values.device)) - mu
        )
    value_noise = _noise("point_noise", point_noise, lead, points)
    if normals is None:
        if normal_mask is not None:
            raise ShapeError("`normal_mask` given without `normals`")
        return _ObservationBlock(sites, value_residual, value_noise, m, None, None, None, None)

    check_normals(normals, points)
    grad_mask = check_mask("normal_mask", normal_mask, lead, points) & m
    grad_mask_k = grad_mask.unsqueeze(-1)
    if not bool(torch.isfinite(normals).logical_or(~grad_mask_k).all()):
        raise InputDataError("`normals` holds NaN or inf at unmasked entries")
    n = torch.where(
        grad_mask_k, normals, torch.ones((), dtype=normals.dtype, device=normals.device) / d**0.5
    )
    length = n.detach().norm(dim=-1)
    tol = NORMAL_TOL.get(n.dtype, 1e-3)
    bad = ((length - 1.0).abs() > tol) & grad_mask
    if bool(bad.any()):
        worst = float(length[bad][0])
        raise InputDataError(
            f"`normals` must be unit length (|n| - 1 within {tol:g}); {int(bad.sum())} are not "
            f"(e.g. |n| = {worst:.4g}). Normalise them first: n / n.norm(dim=-1, keepdim=True)"
        )
    scale = as_tensor("normal_scale", normal_scale, points)
    check_positive("normal_scale", scale.detach())
    scale = scale.reshape(scale.shape + (1, 1))
    grad_residual = torch.where(
        grad_mask_k, n * scale - prior[1], torch.zeros((), dtype=n.dtype, device=n.device)
    )
    noise_n = as_tensor("normal_noise", normal_noise, points)
    # full covariances are recognised by a trailing (N or 1, d, d); anything else is one variance
    # per normal (times I) broadcast to (..., N)
    if noise_n.dim() >= 3 and noise_n.shape[-2:] == (d, d) and noise_n.shape[-3] in (1, N):
        if not bool(torch.isfinite(noise_n).all()):
            raise InputDataError("`normal_noise` holds NaN or inf")
        if not torch.allclose(noise_n, noise_n.mT):
            raise InputDataError("`normal_noise` matrices must be symmetric")
        ev = torch.linalg.eigvalsh(noise_n.detach())
        if bool((ev < -1e-12 * ev.abs().amax(-1, keepdim=True).clamp_min(1.0)).any()):
            raise InputDataError("`normal_noise` matrices must be positive semi-definite")
        grad_noise = torch.broadcast_to(noise_n, lead + (d, d))
    else:
        grad_noise = _noise("normal_noise", noise_n, lead, points)[..., None, None] * torch.eye(
            d, dtype=points.dtype, device=points.device
        )
    return _ObservationBlock(
        sites, value_residual, value_noise, m, sites, grad_residual, grad_noise, grad_mask
    )


class GPIS(nn.Module):
    """Gaussian process implicit surface prior ``f ~ GP(prior_mean, kernel)``.

    A :class:`torch.nn.Module` with the kernel as its submodule (and a tensor prior mean as a
    buffer), so ``.to()``, ``parameters()`` and ``state_dict()`` work as for any module;
    ``.to()`` also moves a :class:`~torch_gpis.potential.Potential` prior mean.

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
            raise ArgumentTypeError(f"`kernel` must be a StationaryKernel, got {type(kernel)!r}")
        if not isinstance(prior_mean, Potential):
            pm = prior_mean.detach() if torch.is_tensor(prior_mean) else torch.as_tensor(prior_mean)
            if not bool(torch.isfinite(pm).all()):
                raise InputDataError(f"`prior_mean` must be finite, got {prior_mean}")
        super().__init__()
        self.kernel = kernel
        if torch.is_tensor(prior_mean):
            self.register_buffer("prior_mean", prior_mean)
        else:
            self.prior_mean = prior_mean

    def __repr__(self) -> str:
        return f"GPIS({self.kernel!r}, prior_mean={self.prior_mean})"

    def to(self, *args, **kwargs) -> GPIS:
        """Move the kernel, a tensor prior mean and a Potential prior mean (in place)."""
        super().to(*args, **kwargs)
        if isinstance(self.prior_mean, Potential):
            device, dtype, _, _ = torch._C._nn._parse_to(*args, **kwargs)
            self.prior_mean = _move_prior(self.prior_mean, device, dtype)
        return self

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

        def gram() -> torch.Tensor:
            return blk.add_noise(
                self.kernel.cov(blk.points, blk.grad_points, blk.points, blk.grad_points)
            )

        # the Gram matrix is factored in place (built again only if it needs jitter)
        L = robust_cholesky(gram(), name="Gram matrix", remake=gram)
        return Posterior(self.kernel, self.prior_mean, [blk], BlockCholesky([L]))
