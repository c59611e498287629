"""Stationary isotropic kernels and their analytic derivative blocks.

A kernel here is a function of the squared distance only, ``k(x, x') = psi(s)`` with
``s = |r|^2`` and ``r = x - x'``. Every covariance between values and derivatives of ``f`` then
follows from the first few derivatives of ``psi`` with respect to ``s`` (``psi_n = d^n psi/ds^n``)
by the chain rule. Writing ``D^n k`` for the n-th derivative of ``k`` with respect to ``r``:

- ``D1_a   = 2 psi_1 r_a``
- ``D2_ab  = 4 psi_2 r_a r_b + 2 psi_1 delta_ab``
- ``D3_abc = 8 psi_3 r_a r_b r_c + 4 psi_2 (delta_ab r_c + delta_ac r_b + delta_bc r_a)``

and, since ``d/dx' = -d/dr``, ``cov(d^A f(x), d^B f(x')) = (-1)^|B| D^(|A|+|B|) k(r)``:

- ``cov(f(x), f(x'))`` = ``k``
- ``cov(f(x), df(x')/dx'_b)`` = ``-D1_b`` = ``(r_b / l^2) k`` for the squared exponential
- ``cov(df(x)/dx_a, f(x'))`` = ``D1_a``
- ``cov(df(x)/dx_a, df(x')/dx'_b)`` = ``-D2_ab`` = ``(delta_ab / l^2 - r_a r_b / l^4) k`` (SE)
- ``cov(d2f(x)/dx_a dx_b, f(x'))`` = ``D2_ab``
- ``cov(d2f(x)/dx_a dx_b, df(x')/dx'_c)`` = ``-D3_abc``

A new stationary kernel is one subclass implementing :meth:`StationaryKernel.radial`.

Kernels are :class:`torch.nn.Module` s. The length scale and the variance are stored as raw,
unconstrained tensors ``raw_length_scale`` and ``raw_variance`` of shape ``batch_shape`` (``()``
for one shared value) and read through smooth constraints
(:mod:`torch_gpis.gp.constraints`), so ``.to()``, ``state_dict()`` and optimisers work as for
any module. The raw parameters are created *frozen* (``requires_grad=False``): a posterior built
from a kernel whose parameters require gradients would record an autograd graph in every
prediction. To learn them, call ``kernel.requires_grad_()`` (the fitter,
:func:`~torch_gpis.gp.fit.fit_hyperparameters`, does) or pass tensors with ``requires_grad``:
these are kept as differentiable buffers, so gradients flow back to them. Python floats become
float64 parameters (exact values); every value is cast to the inputs' device and dtype at use.
"""

from __future__ import annotations

import copy
from abc import ABCMeta, abstractmethod

import torch
from torch import nn

from torch_gpis._validation import broadcast_shapes, check_positive
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.gp.constraints import Constraint, Interval, Positive


class StationaryKernel(nn.Module, metaclass=ABCMeta):
    """Base class of isotropic kernels ``k(x, x') = variance * psi(|x - x'|^2 / length_scale^2)``.

    Args:
        length_scale: Length scale ``l`` (``sigma_w`` of the paper), a positive float or a tensor of
            shape ``batch_shape``.
        variance: Signal variance ``s2`` (``sigma_p^2`` of the paper), same rules.
        length_scale_constraint: How ``raw_length_scale`` maps to ``l`` (default
            :class:`~torch_gpis.gp.constraints.Positive`, a softplus).
        variance_constraint: How ``raw_variance`` maps to ``s2`` (default ``Positive()``).
    """

    def __init__(
        self,
        length_scale: float | torch.Tensor = 1.0,
        variance: float | torch.Tensor = 1.0,
        *,
        length_scale_constraint: Constraint | None = None,
        variance_constraint: Constraint | None = None,
    ):
        super().__init__()
        self.length_scale_constraint = length_scale_constraint or Positive()
        self.variance_constraint = variance_constraint or Positive()
        self.length_scale = length_scale
        self.variance = variance

    def _set(self, name: str, value: float | torch.Tensor, con: Constraint) -> None:
        """Store ``value`` as the raw tensor ``raw_<name>`` (a frozen parameter or a buffer)."""
        check_positive(name, value.detach() if torch.is_tensor(value) else value)
        t = value if torch.is_tensor(value) else torch.tensor(float(value), dtype=torch.float64)
        if not t.is_floating_point():
            t = t.to(torch.float64)
        if not bool(con.admits(t.detach()).all()):
            raise InputDataError(f"`{name}` = {value} lies outside its constraint {con}")
        raw_name = "raw_" + name
        for store in (self._parameters, self._buffers):
            store.pop(raw_name, None)
        if t.requires_grad:  # differentiable input: a buffer that keeps the graph
            self.register_buffer(raw_name, con.inverse(t))
        else:
            raw = con.inverse(t.detach()).clone()
            self.register_parameter(raw_name, nn.Parameter(raw, requires_grad=False))

    @property
    def length_scale(self) -> torch.Tensor:
        """The length scale ``l``, `batch_shape`."""
        return self.length_scale_constraint.transform(self.raw_length_scale)

    @length_scale.setter
    def length_scale(self, value: float | torch.Tensor) -> None:
        self._set("length_scale", value, self.length_scale_constraint)

    @property
    def variance(self) -> torch.Tensor:
        """The signal variance ``s2``, `batch_shape`."""
        return self.variance_constraint.transform(self.raw_variance)

    @variance.setter
    def variance(self, value: float | torch.Tensor) -> None:
        self._set("variance", value, self.variance_constraint)

    @property
    def dtype(self) -> torch.dtype:
        """Dtype of the stored parameters (values are cast to the inputs' dtype at use)."""
        return self.raw_length_scale.dtype

    @property
    def device(self) -> torch.device:
        """Device of the stored parameters."""
        return self.raw_length_scale.device

    def copy_to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> StationaryKernel:
        """A copy on another device/dtype; ``self`` is unchanged (``.to()`` moves in place).

        Differentiable buffers (hyperparameters given with ``requires_grad``) keep their graph.
        """
        new = copy.copy(self)
        new._parameters = {
            k: nn.Parameter(v.detach().to(device=device, dtype=dtype), v.requires_grad)
            for k, v in self._parameters.items()
        }
        new._buffers = {k: v.to(device=device, dtype=dtype) for k, v in self._buffers.items()}
        new._modules = {k: m.copy_to(device, dtype) for k, m in self._modules.items()}
        return new

    def __repr__(self) -> str:
        def fmt(v):
            return f"{float(v):.4g}" if v.numel() == 1 else f"tensor{tuple(v.shape)}"

        ls, s2 = fmt(self.length_scale.detach()), fmt(self.variance.detach())
        return f"{type(self).__name__}(length_scale={ls}, variance={s2})"

    # ----------------------------------------------------------------------------------------
    # what a subclass provides
    @abstractmethod
    def radial(self, s: torch.Tensor, ls: torch.Tensor, order: int) -> list[torch.Tensor]:
        """Unit-variance radial function and its derivatives in the squared distance.

        Args:
            s: Squared distances ``|r|^2``, any shape, >= 0.
            ls: Length scale broadcastable to ``s``.
            order: Highest derivative wanted (0 to 3).

        Returns:
            ``[psi, psi_1, ..., psi_order]``, ``psi_n = d^n psi / ds^n``, each shaped like ``s``.
        """

    def exponential_rate(self, ls: torch.Tensor) -> torch.Tensor | None:
        """``c`` with ``psi_(n+1) = c psi_n`` for all n if the profile is ``exp(c s)``, else None.

        Such a profile lets :meth:`mean_terms` expand the Hessian's sums into matmuls with
        bounded weights (see :meth:`_hessian_expanded`). The default, None, keeps the direct
        differences for the Hessian.
        """
        return None

    def slope_length(self) -> torch.Tensor:
        """The length ``l_g`` of the slope rule ``c = m_d sqrt(s2) / l_g``, `batch_shape`.

        The length scale itself for the single-scale kernels (the rule of
        :func:`~torch_gpis.gp.fit.normal_scale`); a kernel with several scales returns
        ``sqrt(s2 / var(df/dx_a))``, so the slope is the prior's mean gradient norm as for the
        squared exponential.
        """
        return self.length_scale

    def hyper_state(self) -> dict[str, torch.Tensor]:
        """The hyperparameters as constructor keywords (detached): enough to rebuild the kernel."""
        return {"length_scale": self.length_scale.detach(), "variance": self.variance.detach()}

    def scale_free_hyper(self) -> dict[str, torch.Tensor]:
        """Constructor keywords other than ``length_scale`` and ``variance`` (unit-free ones)."""
        return {}

    # ----------------------------------------------------------------------------------------
    # hyperparameters broadcast to the data
    def hyper(self, like: torch.Tensor, extra_dims: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Length scale and variance on ``like``'s device/dtype, with ``extra_dims`` trailing ones.

        The trailing singleton dimensions let them broadcast against pairwise tensors.
        """
        # the constraint maps are a few scalar ops on `batch_shape` tensors, once per call
        opts = {"device": like.device, "dtype": like.dtype}
        ls = self.length_scale.to(**opts)
        s2 = self.variance.to(**opts)
        return ls.reshape(ls.shape + (1,) * extra_dims), s2.reshape(s2.shape + (1,) * extra_dims)

    @property
    def batch_shape(self) -> torch.Size:
        """Broadcast shape of the hyperparameters."""
        return broadcast_shapes(self.raw_length_scale.shape, self.raw_variance.shape)

    @property
    def requires_grad(self) -> bool:
        """Whether a hyperparameter carries gradients (then no in-place fast paths are used)."""
        return self.raw_length_scale.requires_grad or self.raw_variance.requires_grad

    def psi(self, r: torch.Tensor, order: int) -> list[torch.Tensor]:
        """``[psi, ..., psi_order]`` (variance included) at differences ``r`` `(..., M, N, d)`."""
        ls, s2 = self.hyper(r, 2)
        s = r.square().sum(-1)
        return [s2 * p for p in self.radial(s, ls, order)]

    def prior_variance(self, like: torch.Tensor) -> torch.Tensor:
        """``k(x, x)`` as a tensor of shape ``batch_shape`` on ``like``'s device/dtype."""
        ls, s2 = self.hyper(like, 0)
        zero = torch.zeros((), device=like.device, dtype=like.dtype)
        return s2 * self.radial(zero, ls, 0)[0]

    def prior_grad_variance(self, like: torch.Tensor) -> torch.Tensor:
        """Variance of each gradient component ``-D2_aa(0) = -2 psi_1(0)``, `batch_shape`."""
        ls, s2 = self.hyper(like, 0)
        zero = torch.zeros((), device=like.device, dtype=like.dtype)
        return -2.0 * s2 * self.radial(zero, ls, 1)[1]

    # ----------------------------------------------------------------------------------------
    # dense blocks (used for the Gram matrix, the variance and in tests)
    @staticmethod
    def diff(x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
        """Pairwise differences ``r = x1_m - x2_n`` `(..., M, N, d)`.

        Taken directly (not via ``|a|^2 + |b|^2 - 2ab``) so that nearby points lose no precision.
        """
        if x1.shape[-1] != x2.shape[-1]:
            raise ShapeError(
                f"`x1` and `x2` must share d, got {tuple(x1.shape)} and {tuple(x2.shape)}"
            )
        return x1.unsqueeze(-2) - x2.unsqueeze(-3)

    def forward(self, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
        """``cov(f(x1), f(x2))`` `(..., M, N)` (also ``kernel(x1, x2)``)."""
        return self.psi(self.diff(x1, x2), 0)[0]

    def value_grad(self, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
        """``cov(f(x1_m), df(x2_n)/dx_b)`` `(..., M, N, d)`."""
        r = self.diff(x1, x2)
        _, p1 = self.psi(r, 1)
        return -2.0 * p1.unsqueeze(-1) * r

    def grad_value(self, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
        """``cov(df(x1_m)/dx_a, f(x2_n))`` `(..., M, N, d)`."""
        return -self.value_grad(x1, x2)

    def grad_grad(self, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
        """``cov(df(x1_m)/dx_a, df(x2_n)/dx_b)`` `(..., M, N, d, d)`."""
        r = self.diff(x1, x2)
        _, p1, p2 = self.psi(r, 2)
        eye = torch.eye(r.shape[-1], device=r.device, dtype=r.dtype)
        return -(
            4.0 * p2[..., None, None] * r.unsqueeze(-1) * r.unsqueeze(-2)
            + 2.0 * p1[..., None, None] * eye
        )

    def hess_value(self, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
        """``cov(d2f(x1_m)/dx_a dx_b, f(x2_n))`` `(..., M, N, d, d)`."""
        return -self.grad_grad(x1, x2)

    def hess_grad(self, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
        """``cov(d2f(x1_m)/dx_a dx_b, df(x2_n)/dx_c)`` `(..., M, N, d, d, d)` (big; for tests)."""
        r = self.diff(x1, x2)
        _, _, p2, p3 = self.psi(r, 3)
        eye = torch.eye(r.shape[-1], device=r.device, dtype=r.dtype)
        rrr = r[..., :, None, None] * r[..., None, :, None] * r[..., None, None, :]
        sym = (
            eye[:, :, None] * r[..., None, None, :]
            + eye[:, None, :] * r[..., None, :, None]
            + eye[None, :, :] * r[..., :, None, None]
        )
        return -(8.0 * p3[..., None, None, None] * rrr + 4.0 * p2[..., None, None, None] * sym)

    def cov(
        self,
        x1v: torch.Tensor | None,
        x1g: torch.Tensor | None,
        x2v: torch.Tensor | None,
        x2g: torch.Tensor | None,
    ) -> torch.Tensor:
        """Dense covariance between two observation sets in the package's block order.

        An observation set holds value observations at points ``xv`` `(..., Nv, d)` and gradient
        observations at points ``xg`` `(..., Ng, d)` (either may be None). Its rows are ordered
        ``[f(xv_1), ..., f(xv_Nv), df(xg_1)/dx_1, ..., df(xg_1)/dx_d, df(xg_2)/dx_1, ...]``:
        all values first, then the gradients point-major. This order is used everywhere.

        Args:
            x1v: Value points of the first set or None.
            x1g: Gradient points of the first set or None.
            x2v: Value points of the second set or None.
            x2g: Gradient points of the second set or None.

        Returns:
            `(..., Nv1 + d Ng1, Nv2 + d Ng2)` covariance matrix.
        """
        sets1 = [(x, g) for x, g in ((x1v, False), (x1g, True)) if x is not None]
        sets2 = [(x, g) for x, g in ((x2v, False), (x2g, True)) if x is not None]
        if not sets1 or not sets2:
            raise ShapeError("`cov` needs at least one point set on each side")
        d = sets1[0][0].shape[-1]
        # The same point tensors usually serve as value and gradient sites: share r and psi.
        pairs: dict[tuple[int, int], tuple[torch.Tensor, list[torch.Tensor]]] = {}
        for xa, _ in sets1:
            for xb, _ in sets2:
                key = (id(xa), id(xb))
                if key not in pairs:
                    order = max(
                        int(ga) + int(gb)
                        for a, ga in sets1
                        if a is xa
                        for b, gb in sets2
                        if b is xb
                    )
                    r = self.diff(xa, xb)
                    pairs[key] = (r, self.psi(r, order))
        r0 = next(iter(pairs.values()))[0]
        lead = r0.shape[:-3]
        # in-place writes are impossible under autograd or torch.func transforms (vmap, grad)
        tracked = torch._C._are_functorch_transforms_active() or (
            torch.is_grad_enabled()
            and (
                self.requires_grad
                or any(torch.is_tensor(t) and t.requires_grad for t in (x1v, x1g, x2v, x2g))
            )
        )

        def size(x, g):
            return x.shape[-2] * (d if g else 1)

        if tracked:  # autograd path: build blocks and concatenate (out= is not differentiable)
            rows = []
            for xa, ga in sets1:
                cols = []
                for xb, gb in sets2:
                    r, ps = pairs[(id(xa), id(xb))]
                    blk = self._block(r, ps, ga, gb, None)
                    cols.append(
                        blk.reshape(
                            *blk.shape[: -4 if ga and gb else -3 if ga or gb else -2],
                            size(xa, ga),
                            size(xb, gb),
                        )
                    )
                rows.append(torch.cat(cols, -1) if len(cols) > 1 else cols[0])
            return torch.cat(rows, -2) if len(rows) > 1 else rows[0]

        # fast path: every block is written once, straight into its place in K (memory-bound
        # work dominates this at large N, so passes over the n x n matrix are what we save)
        R = sum(size(x, g) for x, g in sets1)
        C = sum(size(x, g) for x, g in sets2)
        K = torch.empty(*lead, R, C, device=r0.device, dtype=r0.dtype)
        i = 0
        for xa, ga in sets1:
            j = 0
            for xb, gb in sets2:
                r, ps = pairs[(id(xa), id(xb))]
                view = K[..., i : i + size(xa, ga), j : j + size(xb, gb)]
                M, N = xa.shape[-2], xb.shape[-2]
                if ga:
                    view = view.unflatten(-2, (M, d))
                if gb:
                    view = view.unflatten(-1, (N, d))
                self._block(r, ps, ga, gb, view)
                j += size(xb, gb)
            i += size(xa, ga)
        return K

    @staticmethod
    def _block(r, ps, ga: bool, gb: bool, out: torch.Tensor | None) -> torch.Tensor:
        """One covariance block from ``r`` `(..., M, N, d)` and ``psi``; written into ``out``.

        Shapes: value/value `(..., M, N)`, value/grad `(..., M, N, d)`, grad/value
        `(..., M, d, N)`, grad/grad `(..., M, d, N, d)`.
        """
        if not ga and not gb:
            return ps[0] if out is None else out.copy_(ps[0])
        if not ga:  # cov(f, grad f) = -D1
            return torch.mul((-2.0 * ps[1]).unsqueeze(-1), r, out=out)
        if not gb:  # cov(grad f, f) = D1
            return torch.mul((2.0 * ps[1]).unsqueeze(-2), r.transpose(-1, -2), out=out)
        # cov(grad f, grad f) = -D2 = -4 psi_2 r_a r_b - 2 psi_1 delta_ab
        a = ((-4.0 * ps[2]).unsqueeze(-1) * r).transpose(-1, -2).unsqueeze(-1)  # (..., M, d, N, 1)
        blk = torch.mul(a, r.unsqueeze(-3), out=out)  # (..., M, d, N, d)
        diag = blk.diagonal(dim1=-3, dim2=-1)  # (..., M, N, d) view of the delta_ab entries
        if out is None:
            eye = torch.eye(r.shape[-1], device=r.device, dtype=r.dtype)
            return blk - 2.0 * ps[1][..., None, :, None] * eye[:, None, :]
        diag.sub_((2.0 * ps[1]).unsqueeze(-1))
        return blk

    # ----------------------------------------------------------------------------------------
    # contracted blocks: the posterior mean and its derivatives without materialising
    # (M, N, d, d, d) tensors
    def mean_terms(
        self,
        xq: torch.Tensor,
        x: torch.Tensor,
        av: torch.Tensor | None,
        ag: torch.Tensor | None,
        order: int,
        *,
        direct: bool = False,
    ) -> list[torch.Tensor]:
        """``sum_n cov(d^k f(xq), obs_n) * weight_n`` for k = 0..order, values and gradients fused.

        With ``r = xq - x_n``, value weights ``a`` and gradient weights ``b``:

        - ``f    = sum psi a - 2 psi_1 (r.b)``
        - ``grad = sum w1 r - 2 psi_1 b``, with ``w1 = 2 psi_1 a - 4 psi_2 (r.b)``
        - ``hess = sum w2 r r^T + (sum w1) I - 4 psi_2 (r b^T + b r^T)``, with
          ``w2 = 4 psi_2 a - 8 psi_3 (r.b)``

        Args:
            xq: Queries `(..., M, d)`.
            x: Observation sites `(..., N, d)`.
            av: Value weights `(..., N)` or None.
            ag: Gradient weights `(..., N, d)` (at the same sites) or None.
            order: 0 (value), 1 (and gradient) or 2 (and Hessian).
            direct: Form the differences `(..., M, N, d)` directly (the reference path) instead
                of the expanded matmul form. Order 2 always takes it for kernels without an
                :meth:`exponential_rate` (Matérn).

        Returns:
            ``[value (..., M)]`` plus ``grad (..., M, d)`` and ``hess (..., M, d, d)`` as asked.
        """
        if order not in (0, 1, 2):
            raise ValueError(f"`order` must be 0, 1 or 2, got {order}")
        if not direct and order < 2:
            return self._mean_terms_expanded(xq, x, av, ag, order)
        if not direct:
            ls, s2 = self.hyper(xq, 2)
            c = self.exponential_rate(ls)
            if c is not None:
                return self._hessian_expanded(xq, x, av, ag, c, s2)
        return self._mean_terms_direct(xq, x, av, ag, order)

    def _mean_terms_direct(self, xq, x, av, ag, order: int) -> list[torch.Tensor]:
        """:meth:`mean_terms` from the direct differences ``r`` `(..., M, N, d)` (the reference)."""
        r = self.diff(xq, x)
        ps = self.psi(r, order + (ag is not None))
        a = av.unsqueeze(-2) if av is not None else None  # (..., 1, N)
        rb = (r * ag.unsqueeze(-3)).sum(-1) if ag is not None else None  # r . b  (..., M, N)

        def comb(ka, kb, ca, cb):  # ca psi_ka a + cb psi_kb (r.b)
            t = None
            if a is not None:
                t = ca * ps[ka] * a
            if rb is not None:
                u = cb * ps[kb] * rb
                t = u if t is None else t + u
            return t

        out = [comb(0, 1, 1.0, -2.0).sum(-1)]
        if order >= 1:
            w1 = comb(1, 2, 2.0, -4.0)
            g = (w1.unsqueeze(-2) @ r).squeeze(-2)
            if ag is not None:
                g = g - 2.0 * ps[1] @ ag
            out.append(g)
        if order >= 2:
            w2 = comb(2, 3, 4.0, -8.0)
            eye = torch.eye(r.shape[-1], device=r.device, dtype=r.dtype)
            h = (r * w2.unsqueeze(-1)).mT @ r + w1.sum(-1)[..., None, None] * eye
            if ag is not None:
                c = (r * ps[2].unsqueeze(-1)).mT @ ag.unsqueeze(
                    -3
                )  # sum psi_2 r b^T (..., M, d, d)
                h = h - 4.0 * (c + c.mT)
            out.append(h)
        return out

    def _mean_terms_expanded(self, xq, x, av, ag, order: int) -> list[torch.Tensor]:
        """Orders 0 and 1 of :meth:`mean_terms` with every sum over sites as a matmul.

        ``s = |q|^2 + |x|^2 - 2 q.x`` and ``r.b = q.b - x.b`` are expanded, so only ``s``,
        the profile and ``r.b`` are pairwise `(..., M, N)` tensors and no `(..., M, N, d)`
        difference is formed: the pairwise work is memory-bound, and this cuts its passes
        several-fold. Both sets are centred on the sites' mean first (a stationary kernel is
        translation invariant), so the expansion loses no precision to the objects' offset.
        The Hessian is expanded only for exponential profiles (:meth:`_hessian_expanded`):
        Matérn's ``psi_3`` diverges at ``r = 0`` and would amplify the expansion's rounding.
        """
        if xq.shape[-1] != x.shape[-1]:
            raise ShapeError(
                f"`x1` and `x2` must share d, got {tuple(xq.shape)} and {tuple(x.shape)}"
            )
        o = x.detach().mean(-2, keepdim=True)  # any point works; the result does not depend on it
        q, y = xq - o, x - o
        s = q @ y.mT
        s = (-2.0 * s + q.square().sum(-1, keepdim=True)) + y.square().sum(-1).unsqueeze(-2)
        s = s.clamp_min(0.0)
        ls, s2 = self.hyper(s, 2)
        ps = self.radial(s, ls, order + (ag is not None))
        scale = s2.squeeze(-1)  # (..., 1): the variance, applied once to the sums
        f = (ps[0] @ av.unsqueeze(-1)).squeeze(-1) if av is not None else None
        rb = None
        if ag is not None:
            xb = (y * ag).sum(-1)  # (..., N)
            if order == 0:
                # sum_n psi_1 (q.b_n - x_n.b_n) = q . (psi_1 @ b) - psi_1 @ (x.b)
                t = ps[1] @ torch.cat([ag, xb.unsqueeze(-1)], -1)
                u = -2.0 * ((q * t[..., :-1]).sum(-1) - t[..., -1])
            else:
                rb = q @ ag.mT - xb.unsqueeze(-2)  # r . b  (..., M, N)
                u = -2.0 * (ps[1] * rb).sum(-1)
            f = u if f is None else f + u
        out = [scale * f]
        if order >= 1:
            w1 = None
            if av is not None:
                w1 = ps[1] * (2.0 * av.unsqueeze(-2))
            if rb is not None:
                u = ps[2] * (-4.0 * rb)
                w1 = u if w1 is None else w1 + u
            # sum_n w1 (q - x_n) = q sum_n w1 - w1 @ x
            g = q * w1.sum(-1, keepdim=True) - w1 @ y
            if ag is not None:
                g = g - 2.0 * (ps[1] @ ag)
            out.append(scale.unsqueeze(-1) * g)
        return out

    def _hessian_expanded(self, xq, x, av, ag, c, s2) -> list[torch.Tensor]:
        """Order 2 of :meth:`mean_terms` for a profile ``psi = exp(c s)`` as matmuls only.

        Then ``psi_n = c^n e``, and with one weight ``t = e (a - 2 c r.b)`` `(..., M, N)`:
        ``f = sum t``, ``grad = 2c (sum t r - sum e b)``,
        ``hess = 4c^2 (sum t r r^T - sum e (r b^T + b r^T)) + 2c (sum t) I``. With ``r = q - y``
        (both centred on the sites' mean), ``sum t r r^T = q q^T sum t - q (t y)^T - (t y) q^T
        + t @ vec(y y^T)`` and ``sum e r b^T = q (e b)^T - e @ vec(y b^T)``, so no
        `(..., M, N, d)` tensor is formed. The weights are bounded, so the expansion's rounding
        stays ``eps (R / l)^2`` relative, ``R`` the sites' spread about their mean, as for the
        squared distances of orders 0/1. ``c`` and ``s2`` carry two trailing ones.
        """
        if xq.shape[-1] != x.shape[-1]:
            raise ShapeError(
                f"`x1` and `x2` must share d, got {tuple(xq.shape)} and {tuple(x.shape)}"
            )
        d = x.shape[-1]
        o = x.detach().mean(-2, keepdim=True)
        q, y = xq - o, x - o
        s = q @ y.mT
        s = (-2.0 * s + q.square().sum(-1, keepdim=True)) + y.square().sum(-1).unsqueeze(-2)
        e = torch.exp(c * s.clamp_min(0.0))  # unit variance; s2 scales the sums
        t = e * av.unsqueeze(-2) if av is not None else None
        if ag is not None:
            rb = q @ ag.mT - (y * ag).sum(-1).unsqueeze(-2)  # r . b  (..., M, N)
            u = e * ((-2.0 * c) * rb)
            t = u if t is None else t + u
        # site moments [y, 1, vec(y y^T)]: one matmul gives sum t y, sum t, sum t y y^T
        one = torch.ones_like(y[..., :1])
        yy = (y.unsqueeze(-1) * y.unsqueeze(-2)).flatten(-2)
        m = t @ torch.cat([y, one, yy], -1)
        v, ts, w = m[..., :d], m[..., d : d + 1], m[..., d + 1 :].unflatten(-1, (d, d))
        if ag is not None:  # [b, vec(y b^T)]: sum e b, sum e y b^T
            yb = (y.unsqueeze(-1) * ag.unsqueeze(-2)).flatten(-2)
            n = e @ torch.cat([ag.expand(*yb.shape[:-1], d), yb], -1)
            v = v + n[..., :d]
            eyb = n[..., d:].unflatten(-1, (d, d))
            w = w + (eyb + eyb.mT)
        # with v = sum t y + sum e b: sum t r - sum e b = q sum t - v, and
        # sum t r r^T - sum e (r b^T + b r^T) = q (q sum t - v)^T - v q^T + w
        g = q * ts - v
        h = q.unsqueeze(-1) * g.unsqueeze(-2) - v.unsqueeze(-1) * q.unsqueeze(-2) + w
        eye = torch.eye(d, device=q.device, dtype=q.dtype)
        h = (4.0 * c * c * s2).unsqueeze(-1) * h + (2.0 * c * s2 * ts).unsqueeze(-1) * eye
        return [(s2 * ts).squeeze(-1), (2.0 * c * s2) * g, h]


class SquaredExponential(StationaryKernel):
    """The paper's Gaussian kernel ``k = s2 exp(-|x - x'|^2 / (2 l^2))`` (infinitely smooth)."""

    def exponential_rate(self, ls: torch.Tensor) -> torch.Tensor:
        """``c = -1 / (2 l^2)``: the profile is ``exp(c s)``."""
        return -0.5 / ls.square()

    def radial(self, s: torch.Tensor, ls: torch.Tensor, order: int) -> list[torch.Tensor]:
        """``psi_n = (-1 / (2 l^2))^n exp(-s / (2 l^2))``."""
        c = -0.5 / ls.square()
        e = torch.exp(c * s)
        out = [e]
        for _ in range(order):
            out.append(out[-1] * c)
        return out


_RHO_MIN = 1e-9  # Matérn's rho floor


def _matern52_profile(s: torch.Tensor, ls: torch.Tensor, order: int) -> list[torch.Tensor]:
    """``[m, m_1, ..., m_order]``: the Matérn 5/2 profile and its derivatives in ``s = |r|^2``.

    ``rho = sqrt(5 s) / l`` is clamped from below at 1e-9 so ``m_3 ~ 1 / rho`` stays finite.
    """
    c2 = 5.0 / ls.square()
    rho = torch.sqrt(c2 * s.clamp_min(0.0) + _RHO_MIN**2)
    e = torch.exp(-rho)
    out = [(1.0 + rho + rho.square() / 3.0) * e]
    if order >= 1:
        out.append(-(c2 / 6.0) * (1.0 + rho) * e)
    if order >= 2:
        out.append((c2.square() / 12.0) * e)
    if order >= 3:
        out.append(-(c2**3 / 24.0) * e / rho)
    if order >= 4:
        raise ValueError("Matern52 provides derivatives up to order 3")
    return out


class Matern52(StationaryKernel):
    """Matérn 5/2 kernel ``s2 (1 + rho + rho^2/3) exp(-rho)``, ``rho = sqrt(5) |r| / l``.

    Twice mean-square differentiable, so value and gradient observations and the posterior
    mean's gradient are well defined; the mean's Hessian exists everywhere but is only
    continuous away from gradient-observation sites (``psi_3`` diverges like ``1/rho`` at
    ``rho = 0`` and is multiplied by terms that vanish like ``rho^3``; ``rho`` is clamped from
    below so the product stays finite).
    """

    def radial(self, s: torch.Tensor, ls: torch.Tensor, order: int) -> list[torch.Tensor]:
        """Closed forms of ``d^n/ds^n`` of the Matérn 5/2 profile."""
        return _matern52_profile(s, ls, order)


class TwoScaleSquaredExponential(StationaryKernel):
    """A sum of two squared exponentials: a long scale for the body, a short one for detail.

    ``k = s2 [(1 - w) exp(-|r|^2 / (2 l^2)) + w exp(-|r|^2 / (2 (rho l)^2))]``: ``l`` is the
    long length scale, ``rho`` in ``(0, 1)`` the short scale's ratio to it and ``w`` in
    ``(0, 1)`` the share of the variance on the short scale. A sum of kernels is a kernel and
    its derivative blocks are the sums of the parts', so the profile ``psi(s)`` is all the base
    class needs; the posterior mean's Hessian is the sum of two expanded exponential terms.

    Args:
        length_scale: Long length scale ``l`` (float or `batch_shape` tensor).
        variance: Total signal variance ``s2``.
        short_ratio: ``rho``, the short length scale over the long one.
        short_weight: ``w``, the short scale's share of the variance.
        length_scale_constraint: As for :class:`StationaryKernel`.
        variance_constraint: As for :class:`StationaryKernel`.
        short_ratio_constraint: Default ``Interval(0.02, 0.98, log=True)``.
        short_weight_constraint: Default ``Interval(0.001, 0.999)`` (a logit scale;
            :class:`TwoScaleMatern52`'s starts at 0.01).
    """

    #: Bounds of the default ``short_weight_constraint``.
    short_weight_bounds: tuple[float, float] = (0.001, 0.999)

    def __init__(
        self,
        length_scale: float | torch.Tensor = 1.0,
        variance: float | torch.Tensor = 1.0,
        short_ratio: float | torch.Tensor = 0.3,
        short_weight: float | torch.Tensor = 0.5,
        *,
        length_scale_constraint: Constraint | None = None,
        variance_constraint: Constraint | None = None,
        short_ratio_constraint: Constraint | None = None,
        short_weight_constraint: Constraint | None = None,
    ):
        super().__init__(
            length_scale,
            variance,
            length_scale_constraint=length_scale_constraint,
            variance_constraint=variance_constraint,
        )
        self.short_ratio_constraint = short_ratio_constraint or Interval(0.02, 0.98, log=True)
        self.short_weight_constraint = short_weight_constraint or Interval(
            *self.short_weight_bounds
        )
        self._set("short_ratio", short_ratio, self.short_ratio_constraint)
        self._set("short_weight", short_weight, self.short_weight_constraint)

    @property
    def short_ratio(self) -> torch.Tensor:
        """``rho``, the short length scale over the long one, `batch_shape`."""
        return self.short_ratio_constraint.transform(self.raw_short_ratio)

    @property
    def short_weight(self) -> torch.Tensor:
        """``w``, the short scale's share of the variance, `batch_shape`."""
        return self.short_weight_constraint.transform(self.raw_short_weight)

    @property
    def batch_shape(self) -> torch.Size:
        """Broadcast shape of all four hyperparameters."""
        return broadcast_shapes(
            self.raw_length_scale.shape,
            self.raw_variance.shape,
            self.raw_short_ratio.shape,
            self.raw_short_weight.shape,
        )

    @property
    def requires_grad(self) -> bool:
        """Whether a hyperparameter carries gradients."""
        return any(t.requires_grad for t in (*self._parameters.values(), *self._buffers.values()))

    def __repr__(self) -> str:
        def fmt(v):
            v = v.detach()
            return f"{float(v):.4g}" if v.numel() == 1 else f"tensor{tuple(v.shape)}"

        return (
            f"{type(self).__name__}(length_scale={fmt(self.length_scale)}, "
            f"variance={fmt(self.variance)}, short_ratio={fmt(self.short_ratio)}, "
            f"short_weight={fmt(self.short_weight)})"
        )

    def _parts(self, ls: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Rates ``c_1 = -1 / (2 l^2)``, ``c_2 = c_1 / rho^2`` and ``w``, shaped like ``ls``.

        ``ls`` is the length scale with trailing singleton dimensions (:meth:`hyper`); the
        ratio and weight get the same number of them.
        """
        extra = ls.dim() - self.raw_length_scale.dim()
        rho = self.short_ratio.to(device=ls.device, dtype=ls.dtype)
        w = self.short_weight.to(device=ls.device, dtype=ls.dtype)
        rho = rho.reshape(rho.shape + (1,) * max(extra, 0))
        w = w.reshape(w.shape + (1,) * max(extra, 0))
        c1 = -0.5 / ls.square()
        return c1, c1 / rho.square(), w

    def radial(self, s: torch.Tensor, ls: torch.Tensor, order: int) -> list[torch.Tensor]:
        """``psi_n = (1 - w) c_1^n exp(c_1 s) + w c_2^n exp(c_2 s)``."""
        c1, c2, w = self._parts(ls)
        a, b = (1.0 - w) * torch.exp(c1 * s), w * torch.exp(c2 * s)
        out = [a + b]
        for _ in range(order):
            a, b = a * c1, b * c2
            out.append(a + b)
        return out

    def slope_length(self) -> torch.Tensor:
        """``1 / sqrt((1 - w) / l^2 + w / (rho l)^2)``: the gradient variance is ``s2 / l_g^2``."""
        rho, w = self.short_ratio, self.short_weight
        return self.length_scale / ((1.0 - w) + w / rho.square()).sqrt()

    def hyper_state(self) -> dict[str, torch.Tensor]:
        """Length scale, variance, ratio and weight as constructor keywords (detached)."""
        return {**super().hyper_state(), **self.scale_free_hyper()}

    def scale_free_hyper(self) -> dict[str, torch.Tensor]:
        """``short_ratio`` and ``short_weight`` (unchanged when lengths are rescaled)."""
        return {
            "short_ratio": self.short_ratio.detach(),
            "short_weight": self.short_weight.detach(),
        }

    def mean_terms(self, xq, x, av, ag, order: int, *, direct: bool = False) -> list[torch.Tensor]:
        """As :meth:`StationaryKernel.mean_terms`; order 2 sums the two expanded SE parts."""
        if order != 2 or direct:
            return super().mean_terms(xq, x, av, ag, order, direct=direct)
        ls, s2 = self.hyper(xq, 2)
        c1, c2, w = self._parts(ls)
        one = self._hessian_expanded(xq, x, av, ag, c1, s2 * (1.0 - w))
        two = self._hessian_expanded(xq, x, av, ag, c2, s2 * w)
        return [p + q for p, q in zip(one, two, strict=True)]


class TwoScaleMatern52(TwoScaleSquaredExponential):
    """A long squared exponential for the body plus a short Matérn 5/2 for the detail.

    ``k = s2 [(1 - w) exp(-|r|^2 / (2 l^2)) + w m(|r| / (rho l))]`` with the Matérn 5/2
    profile ``m`` of :class:`Matern52`; the hyperparameters and constraints of
    :class:`TwoScaleSquaredExponential`, but for the share's floor (below). The short part
    is only twice mean-square differentiable, so the posterior mean can bend at a crease
    where the smooth short exponential has to round it. Its Hessian terms take the direct
    differences (Matérn's ``psi_3`` diverges at ``r = 0``; see :class:`Matern52`).

    The short share ``w`` is kept at 0.01 or more by default: with dense points the likelihood
    has a second optimum where the short part shrinks to a nugget below the points' spacing
    and its share runs to the bound, which leaves one smooth scale that rounds every crease
    (docs/experiments.md).
    """

    short_weight_bounds = (0.01, 0.999)

    def radial(self, s: torch.Tensor, ls: torch.Tensor, order: int) -> list[torch.Tensor]:
        """``psi_n = (1 - w) c_1^n exp(c_1 s) + w m_n(s; rho l)``."""
        c1, c2, w = self._parts(ls)
        short = _matern52_profile(s, (-0.5 / c2).sqrt(), order)
        a = (1.0 - w) * torch.exp(c1 * s)
        out = [a + w * short[0]]
        for n in range(1, order + 1):
            a = a * c1
            out.append(a + w * short[n])
        return out

    def slope_length(self) -> torch.Tensor:
        """``1 / sqrt((1 - w) / l^2 + (5 / 3) w / (rho l)^2)``: gradient variance ``s2 / l_g^2``."""
        rho, w = self.short_ratio, self.short_weight
        return self.length_scale / ((1.0 - w) + (5.0 / 3.0) * w / rho.square()).sqrt()

    def mean_terms(self, xq, x, av, ag, order: int, *, direct: bool = False) -> list[torch.Tensor]:
        """As :meth:`StationaryKernel.mean_terms` (order 2 takes the direct differences)."""
        return StationaryKernel.mean_terms(self, xq, x, av, ag, order, direct=direct)


__all__ = [
    "Matern52",
    "SquaredExponential",
    "StationaryKernel",
    "TwoScaleMatern52",
    "TwoScaleSquaredExponential",
]
