"""A shaped prior mean fitted to surface points: a bounded ellipsoid potential.

A GP with a constant bias and a length scale shorter than the object pulls the interior back to
the bias: the estimate turns into a hollow shell (docs/model.md). A prior mean that is
already negative inside the observed points fixes that; the GP then only models the residual.

:class:`EllipsoidMean` is such a prior:

    ``m(x) = tanh(s(x) / tau)``,  ``s(x) = R (sqrt(rho^2 + eps^2) - sqrt(1 + eps^2))``,
    ``rho^2 = (x - c)^T A (x - c)``

with ``c`` the points' centroid and ``A = (d Sigma)^-1`` from their covariance ``Sigma`` (exact
for points uniform on a sphere's surface, a fair ellipsoid for other blobs; ``R`` is its
geometric-mean radius so that ``s`` is a distance near the surface). ``tanh`` rather than the
parametric shapes' ``1 - exp(-s / tau)`` because it is *bounded*: ``-1`` deep inside (the
interior value Williams & Fitzgibbon give their pseudo-observations) and ``1`` far outside (the
bias), so where the true object is concave and the ellipsoid too fat the GP residual (variance
``~1``) can still lift the mean above zero from a few observations. Its slope on the ellipsoid
is ``1 / tau``, which the estimator ties to the gradient a unit normal implies. ``eps = 0.1``
smooths the centre (as for :class:`~torch_gpis.shapes.Sphere`).

The radial ``s`` has slope ``R / a`` across an axis of length ``a``: on a flat object (a plate
13 x 15 x 4 cm) the prior is 2.5 times steeper across the plate than the slope the normals
imply, the GP's residual gradient is large and of one sign over the whole face, and the
posterior rings into a phantom lobe above it (``f < 0`` a few centimetres over the top).
``unit_slope=True`` uses the first-order (Sampson) distance to the ellipsoid instead,

    ``s(x) = (w - w_0) w / n``,  ``w = sqrt(rho^2 + eps^2)``,  ``n = sqrt(|A q|^2 + delta^2)``

whose gradient on the ellipsoid is the unit normal in every direction (``delta^2 =
eps_n^2 tr(A) / d`` keeps the centre finite; it changes the slope on the surface by under 1 %).
"""

from __future__ import annotations

import torch

from torch_gpis._validation import broadcast_shapes, check_points, check_same_device_dtype
from torch_gpis.errors import ShapeError
from torch_gpis.potential import Potential

_EPS = 0.1  # core smoothing of rho, relative to the ellipsoid's size
_EPS_N = 0.05  # smoothing of |A q| in the unit-slope distance, relative to sqrt(tr(A) / d)


class EllipsoidMean(Potential):
    """Bounded ellipsoid potential ``tanh(s(x) / tau)`` with analytic gradient and Hessian.

    Args:
        center: Centres `(..., d)`.
        shape: SPD matrices ``A`` `(..., d, d)`; the ellipsoid is ``(x-c)^T A (x-c) = 1``.
        radius: Geometric-mean radius ``R`` `(...)` that turns ``rho - 1`` into a length.
        tau: Slope length `(...)`: ``|grad m| = 1 / tau`` on the surface (for a sphere; on
            any ellipsoid with ``unit_slope``).
        unit_slope: Use the first-order distance to the ellipsoid (slope ``1 / tau`` across
            every axis) instead of the radial one (see the module notes).
    """

    def __init__(
        self,
        center: torch.Tensor,
        shape: torch.Tensor,
        radius: torch.Tensor,
        tau: torch.Tensor,
        unit_slope: bool = False,
    ) -> None:
        if center.dim() < 1 or shape.shape[-2:] != (center.shape[-1],) * 2:
            raise ShapeError(
                f"`shape` must be (..., d, d) for `center` (..., d); got {tuple(shape.shape)} "
                f"and {tuple(center.shape)}"
            )
        for name, t in (("shape", shape), ("radius", radius), ("tau", tau)):
            check_same_device_dtype(name, t, "center", center)
        self.center, self.shape, self.radius, self.tau = center, shape, radius, tau
        self.unit_slope = bool(unit_slope)

    @property
    def dim(self) -> int:
        """Input dimension ``d``."""
        return self.center.shape[-1]

    @property
    def batch_shape(self) -> torch.Size:
        """Broadcast of the parameters' batch shapes."""
        return torch.broadcast_shapes(
            self.center.shape[:-1], self.shape.shape[:-2], self.radius.shape, self.tau.shape
        )

    @property
    def dtype(self) -> torch.dtype:
        """Dtype of the parameters."""
        return self.center.dtype

    @property
    def device(self) -> torch.device:
        """Device of the parameters."""
        return self.center.device

    def _terms(self, x: torch.Tensor, order: int):
        check_points("x", x, d=self.dim)
        check_same_device_dtype("x", x, "center", self.center)
        q = x - self.center.unsqueeze(-2)  # (..., M, d)
        aq = q @ self.shape  # A symmetric: (A q)^T row form
        w = ((q * aq).sum(-1) + _EPS**2).sqrt()  # (..., M)
        tau = self.tau.unsqueeze(-1)
        w0 = (1.0 + _EPS**2) ** 0.5
        if self.unit_slope:
            s, gs, hs = self._unit_slope_terms(q, aq, w, w0, order)
        else:
            R = self.radius.unsqueeze(-1)
            s = R * (w - w0)
            gs = (R / w).unsqueeze(-1) * aq if order else None  # grad s
            hs = None
            if order == 2:
                hs = (R / w)[..., None, None] * (
                    self.shape.unsqueeze(-3)
                    - aq.unsqueeze(-1) * aq.unsqueeze(-2) / (w * w)[..., None, None]
                )
        t = torch.tanh(s / tau)
        out = [t]
        if order == 0:
            return out
        sech2 = 1.0 - t * t
        d1 = sech2 / tau  # dm/ds
        out.append(d1.unsqueeze(-1) * gs)
        if order == 1:
            return out
        d2 = -2.0 * t * sech2 / (tau * tau)  # d2m/ds2
        out.append(
            d1[..., None, None] * hs + d2[..., None, None] * gs.unsqueeze(-1) * gs.unsqueeze(-2)
        )
        return out

    def _unit_slope_terms(self, q, aq, w, w0: float, order: int):
        """``s = u / n`` (module notes), its gradient and Hessian; ``u = (w - w0) w``."""
        a = self.shape.unsqueeze(-3)  # (..., 1, d, d)
        d = self.dim
        delta2 = _EPS_N**2 * self.shape.diagonal(dim1=-2, dim2=-1).sum(-1) / d  # (...)
        a2q = aq @ self.shape  # A^2 q (row form)
        n = ((aq * aq).sum(-1) + delta2.unsqueeze(-1)).sqrt()
        u = (w - w0) * w
        s = u / n
        if order == 0:
            return s, None, None
        gu = (2.0 - w0 / w).unsqueeze(-1) * aq  # grad u = 2 A q - w0 A q / w
        gn = a2q / n.unsqueeze(-1)
        gs = gu / n.unsqueeze(-1) - (u / n**2).unsqueeze(-1) * gn
        if order == 1:
            return s, gs, None
        outer = lambda v1, v2: v1.unsqueeze(-1) * v2.unsqueeze(-2)  # noqa: E731
        hw = (a - outer(aq, aq) / (w * w)[..., None, None]) / w[..., None, None]
        hu = 2.0 * a - w0 * hw
        hn = ((a @ a) - outer(a2q, a2q) / (n * n)[..., None, None]) / n[..., None, None]
        n_ = n[..., None, None]
        u_ = u[..., None, None]
        hs = (
            hu / n_
            - (outer(gu, gn) + outer(gn, gu)) / n_**2
            - u_ * hn / n_**2
            + 2.0 * u_ * outer(gn, gn) / n_**3
        )
        return s, gs, hs

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """Value `(..., M)` at queries `(..., M, d)`."""
        return self._terms(x, 0)[0]

    def mean_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Value `(..., M)` and gradient `(..., M, d)`."""
        f, g = self._terms(x, 1)
        return f, g

    def mean_grad_hess(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Value `(..., M)`, gradient `(..., M, d)` and Hessian `(..., M, d, d)`."""
        f, g, h = self._terms(x, 2)
        return f, g, h


def fit_ellipsoid(
    points: torch.Tensor,
    mask: torch.Tensor,
    tau: torch.Tensor,
    shrink: float = 1.0,
    unit_slope: bool = False,
) -> EllipsoidMean:
    """The :class:`EllipsoidMean` of the points' first two moments.

    Args:
        points: Surface points `(..., N, d)`.
        mask: `(..., N)` bool, True for real points.
        tau: Slope length `(...)` of the prior (the GP's ``1 / normal_scale``).
        shrink: Scale of the ellipsoid's axes (< 1 keeps it inside non-convex objects).
        unit_slope: Slope ``1 / tau`` across every axis (:class:`EllipsoidMean`).

    Returns:
        The fitted prior mean (differentiable in ``tau``).
    """
    d = points.shape[-1]
    w = mask.to(points.dtype)
    n = w.sum(-1).clamp_min(1.0)
    c = (points * w.unsqueeze(-1)).sum(-2) / n.unsqueeze(-1)
    q = (points - c.unsqueeze(-2)) * w.unsqueeze(-1)
    cov = q.mT @ q / n[..., None, None]
    # a floor on the smallest axis keeps flat or collinear point sets (few touches) well posed
    scale = cov.diagonal(dim1=-2, dim2=-1).sum(-1) / d
    eye = torch.eye(d, dtype=points.dtype, device=points.device)
    cov = cov + 1e-2 * scale[..., None, None] * eye
    axes2 = d * shrink**2 * cov
    shape = torch.linalg.inv(axes2)
    radius = torch.linalg.det(axes2).clamp_min(torch.finfo(points.dtype).tiny) ** (0.5 / d)
    return EllipsoidMean(c, 0.5 * (shape + shape.mT), radius, tau, unit_slope=unit_slope)


def prior_terms(prior_mean, x: torch.Tensor, order: int) -> list[torch.Tensor]:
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
