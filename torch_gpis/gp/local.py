"""Local GP experts: a GPIS over many observations as a smooth blend of small dense posteriors.

The dense posterior factorises a ``(d + 1) N`` square Gram matrix, which ends at a few thousand
observations with normals. :class:`LocalGPIS` partitions space into a regular grid of cells
(:mod:`torch_gpis.gp.partition`); each cell conditions a dense :class:`~torch_gpis.gp.gpis.GPIS`
on the observations within ``overlap`` of the region it serves, and predictions blend the cells
with a C2 partition of unity. Cost is linear in the observations (for a fixed density) and in
the queries (condition + ``mean_and_grad``: 9.1x-10.6x the CPU time from N = 10 000 with
100 000 queries to N = 100 000 with a million, float64, one thread). See docs/model.md (Local
experts) for the model and docs/experiments.md for the measured accuracy and scaling.

- **A shared coarse prior mean.** Off the surface the dense mean's tail towards the prior
  depends on data many length scales away (an expert that sees every observation within 7 l of
  its query still misses the dense gradient there by ~3e-4), so experts with a constant prior
  each revert to it at their own rate and disagree. All experts therefore share one prior mean:
  a GP on a spatially thinned subset (one point per cube of side ``coarse_spacing``), dense
  when that subset has at most ``coarse_dense_max`` points per object, else itself a
  :class:`LocalGPIS` with its own coarse level: at the first coarse level cells and ramps
  twice the experts', overlap four times; beyond it each level thins twice as coarse and
  grows cells, ramps and overlap 1.5 times, so that its experts hold ~0.6x the points of the
  level above and cost ~0.1x its factor work. The experts condition on the residuals to
  it and model only the local detail, whose reach is short.
- All cells of all objects are conditioned as batched, padded, masked dense posteriors. Cells
  are sorted by size and grouped so that each group pads to its own largest cell and its Gram
  matrices stay within :data:`BUCKET_ELEMENTS`.
- A query is evaluated only in the ``<= 2^d`` cells whose support holds it (a gather), and the
  blend ``f = m + sum_j w_j r_j`` (``m`` the shared prior mean, ``r_j`` expert ``j``'s data
  term, ``sum_j w_j = 1``) gets its gradient and Hessian by the product rule, so they are the
  exact derivatives of the blended mean and are continuous across cell faces.
- Cells whose data region holds no observation are not built: there the mean is the prior
  mean (the coarse level, or the model's prior beyond it).
- The variance is the blend of the experts' variances, capped by the coarse level's: each is
  the exact posterior variance given a subset of the observations, so each bounds the dense
  variance from above and the smaller is kept (continuous, not smooth where they cross).
- :meth:`LocalPosterior.update` re-conditions only the cells whose data regions the new
  observations fall in; the other cells' posteriors are shared, not recomputed. The coarse
  level is kept (it is the prior mean fixed at condition time): an update that densifies a
  region it saw is as accurate as conditioning on all, but in a region it did not see the
  experts have only the model's prior as far field (as with ``coarse=False``); condition
  again to refresh it.
- Memory is bounded (``cache_bytes``): experts are conditioned on first use and the least
  recently used factors are dropped.
"""

from __future__ import annotations

import math

import torch

from torch_gpis._masks import true_first
from torch_gpis._validation import (
    broadcast_shapes,
    check_floating,
    check_min_dim,
    check_same_device_dtype,
)
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.gp.gpis import GPIS
from torch_gpis.gp.kernels import StationaryKernel
from torch_gpis.gp.local_cache import ExpertGroup, FactorCache
from torch_gpis.gp.local_data import LocalData, prepare, update_kwargs
from torch_gpis.gp.partition import data_cells, query_cells, thin
from torch_gpis.potential import Potential

# Largest number of Gram-matrix entries conditioned at once (a group of cells): bounds the peak
# memory of conditioning (Gram matrix and factor) to a few times this many floats. Both chunk
# sizes keep most temporaries near glibc's largest heap-served block (32 MB): larger ones are
# fresh mmaps whose pages fault on every use (at 2^25 / 2^24 a quarter of the CPU time of a
# 10 000-point fit was system time; at 2^22 / 2^21 a tenth, at the same user time). A cell
# larger than a group (a coarse level's, up to ~6000 rows) still maps its Gram matrix fresh;
# that matrix is factored in place (robust_cholesky's ``remake``), so no second buffer of its
# size faults too: at N = 100 000 the system time is 4-5 % of the CPU time (was 29 %).
BUCKET_ELEMENTS = 2**22
# A group of cells pads to its first (largest) cell; a cell smaller than this fraction of it
# starts a new group (the padded Cholesky then wastes at most ~1 / PAD_RATIO^3 of its work).
PAD_RATIO = 0.8
# Pairwise (query, observation) entries evaluated per chunk of a group's queries.
QUERY_ELEMENTS = 2**21
# From one level to the next coarser one the thinning spacing grows by COARSE_GROWTH (the data
# get ~COARSE_GROWTH^2 sparser on a surface). From the model to its first coarse level (whose
# far field the experts rely on) cells, overlap and ramps grow by the COARSE_FIRST_* factors;
# beyond it all three grow by COARSE_DEEP_GROWTH. At 2 (the earlier chain) every coarse expert
# held about the same number of points, so a deeper level cost a quarter of the one above and
# the levels that appear between N = 10 000 and 100 000 added a third to the factor work; at
# 1.5 each level's experts hold ~0.6x the points of the one above and cost ~0.1x its factor
# flops (N = 100 000: 1.9 TF for the deep levels instead of 6.8), within the accuracy targets
# (docs/experiments.md). At 1 (the first coarse level's geometry kept) the deep levels miss the
# far field: p99 gradient error 6.9e-2 in the chain row.
COARSE_GROWTH = 2.0
COARSE_FIRST_CELL_GROWTH = 2.0
COARSE_FIRST_OVERLAP_GROWTH = 4.0
COARSE_FIRST_BLEND_GROWTH = 2.0
COARSE_DEEP_GROWTH = 1.5
# At the coarse level's own observations the experts take the residual as zero (True) rather
# than y - coarse mean (False, the earlier form, kept to compare): see docs/model.md.
ZERO_COARSE_RESIDUALS = True


def _hyper_max(v) -> float:
    return float(v.detach().max()) if torch.is_tensor(v) else float(v)


class LocalGPIS:
    """GPIS over many observations by blending local dense experts on a grid of cells.

    Args:
        kernel: A :class:`~torch_gpis.gp.kernels.StationaryKernel` (hyperparameters may be
            batched over objects).
        prior_mean: The bias far from any object, a float or `batch_shape` tensor, or a
            :class:`~torch_gpis.potential.Potential`, unbatched or with a 1-D batch shape.
        cell_size: Side of the grid's cells; default 3 length scales.
        overlap: Data margin of each cell: an expert conditions on every observation within
            this distance of the region it serves; default 0.75 length scales (enough with
            the coarse level; without it even 2 length scales miss the far tail).
        blend: Half-width of the ramps between neighbouring cells, ``<= cell_size / 2``;
            default ``cell_size / 4`` (the blend's gradient error is the experts'
            disagreement times ``~1 / blend``; wider ramps cost larger data regions and more
            experts per query).
        cache_bytes: Bound on the memory of the experts' Cholesky factors kept between calls
            (shared by all levels). Experts are conditioned on first use; beyond the bound the
            least recently used are dropped and conditioned again when next needed (so memory
            stays bounded at any N, at the price of recomputation). None keeps all.
        coarse: Use the coarse level as the experts' shared prior mean (the default; False:
            the model's prior mean, as when every expert sees all data).
        coarse_spacing: Side of the cubes the coarse level thins the data with (one point per
            cube and object); default 0.5 length scales.
        coarse_dense_max: Largest thinned subset (points per object) conditioned densely;
            beyond it the coarse level is a :class:`LocalGPIS` itself.
    """

    def __init__(
        self,
        kernel: StationaryKernel,
        prior_mean: float | torch.Tensor | Potential = 1.0,
        cell_size: float | None = None,
        overlap: float | None = None,
        blend: float | None = None,
        cache_bytes: int | None = 2**30,
        coarse: bool = True,
        coarse_spacing: float | None = None,
        coarse_dense_max: int = 2000,
    ):
        self.gp = GPIS(kernel, prior_mean)  # validates kernel and prior mean
        if isinstance(prior_mean, Potential) and len(getattr(prior_mean, "batch_shape", ())) > 1:
            raise ShapeError(
                "`prior_mean`: LocalGPIS takes an unbatched Potential or one with a 1-D batch "
                f"shape (one per object) as prior mean, got batch shape "
                f"{tuple(prior_mean.batch_shape)}"
            )
        ls = _hyper_max(kernel.length_scale)
        self.cell_size = 3.0 * ls if cell_size is None else float(cell_size)
        self.overlap = 0.75 * ls if overlap is None else float(overlap)
        self.blend = self.cell_size / 4.0 if blend is None else float(blend)
        self.coarse = bool(coarse)
        self.coarse_spacing = 0.5 * ls if coarse_spacing is None else float(coarse_spacing)
        self.coarse_dense_max = int(coarse_dense_max)
        if self.coarse_dense_max < 1:
            raise InputDataError(f"`coarse_dense_max` must be >= 1, got {coarse_dense_max}")
        for name, v in (
            ("cell_size", self.cell_size),
            ("blend", self.blend),
            ("coarse_spacing", self.coarse_spacing),
        ):
            if not math.isfinite(v) or v <= 0:
                raise InputDataError(f"`{name}` must be finite and > 0, got {v}")
        if not math.isfinite(self.overlap) or self.overlap < 0:
            raise InputDataError(f"`overlap` must be finite and >= 0, got {self.overlap}")
        if cache_bytes is not None and cache_bytes < 0:
            raise InputDataError(f"`cache_bytes` must be >= 0 or None, got {cache_bytes}")
        self._cache = FactorCache(cache_bytes)
        self._level = 0  # 0: the user's model; k: its k-th coarse level
        if self.blend > 0.5 * self.cell_size:
            raise InputDataError(
                f"`blend` must be <= cell_size / 2 = {0.5 * self.cell_size:g}, got {self.blend:g}"
            )

    @property
    def kernel(self) -> StationaryKernel:
        """The kernel shared by all experts."""
        return self.gp.kernel

    @property
    def prior_mean(self):
        """The prior mean."""
        return self.gp.prior_mean

    def __repr__(self) -> str:
        return (
            f"LocalGPIS({self.kernel!r}, prior_mean={self.prior_mean}, "
            f"cell_size={self.cell_size:g}, overlap={self.overlap:g}, blend={self.blend:g}, "
            f"coarse={self.coarse}, coarse_spacing={self.coarse_spacing:g})"
        )

    # ----------------------------------------------------------------------------------------
    def _shapes(self) -> tuple:
        """Batch shapes the model's hyperparameters and prior mean contribute."""
        pm = self.prior_mean
        if isinstance(pm, Potential):
            return (self.kernel.batch_shape, torch.Size(pm.batch_shape))
        return (self.kernel.batch_shape,) + ((pm.shape,) if torch.is_tensor(pm) else ())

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
    ) -> LocalPosterior:
        """Condition the local experts; same arguments as :meth:`GPIS.condition`.

        Args:
            points: Observation sites `(..., N, d)`, N >= 1.
            normals: Unit outward normals `(..., N, d)` or None.
            point_noise: Value-noise variance: a float or `(..., N)`.
            normal_noise: Gradient-noise covariance: a float, `(..., N)` or `(..., N, d, d)`.
            mask: `(..., N)` bool, True where the observation is real.
            normal_mask: `(..., N)` bool, True where the point's normal is observed.
            values: Observed values `(..., N)`; default 0 (surface points).
            normal_scale: Gradient magnitude a unit normal implies, float or `batch_shape`.

        Returns:
            The :class:`LocalPosterior`.
        """
        batch, data = prepare(
            points,
            normals,
            point_noise,
            normal_noise,
            mask,
            normal_mask,
            values,
            normal_scale,
            shapes=self._shapes(),
        )
        pm = self.prior_mean
        if isinstance(pm, Potential) and len(pm.batch_shape) and pm.batch_shape != batch:
            raise ShapeError(
                f"`prior_mean`: a batched Potential must have the posterior's batch shape "
                f"{tuple(batch)}, got {tuple(pm.batch_shape)}"
            )
        return self._posterior(batch, data)

    # ----------------------------------------------------------------------------------------
    def _posterior(self, batch: torch.Size, data: LocalData) -> LocalPosterior:
        """The coarse level (if any), its mean at the observations, then the local experts."""
        coarse, keep = self._coarse(batch, data) if self.coarse else (None, None)
        data.pv, data.pg = _prior_at(self.prior_mean, coarse, data, batch)
        if coarse is not None and ZERO_COARSE_RESIDUALS:
            # the coarse level holds these observations already: the experts take their
            # residuals as zero (with their noise), so that a noisy observation is not
            # counted twice (the residual field given the coarse level vanishes there up to
            # that noise)
            data.pv = torch.where(keep, data.y, data.pv)
            if data.pg is not None:
                obs = data.scale[:, None, None] * data.n
                data.pg = torch.where((keep & data.nm).unsqueeze(-1), obs, data.pg)
        return LocalPosterior._build(self, batch, data, None, None, coarse)

    def _coarse(self, batch: torch.Size, data: LocalData):
        """The posterior on a spatially thinned subset: dense if small enough, else local.

        Returns:
            A :class:`~torch_gpis.gp.gpis.Posterior` of batch `(B,)`, a :class:`LocalPosterior`
            of the model's batch shape, or None when every observation is masked; and the
            kept observations `(B, N)` bool.
        """
        B = data.x.shape[0]
        keep = thin(data.x, data.m, self.coarse_spacing)
        n = int(keep.sum(-1).max())
        if n == 0:
            return None, keep
        idx = true_first(keep)[:, :n]
        sub = data.take(idx, keep.gather(1, idx))
        if n <= self.coarse_dense_max:
            gp = self._cell_gp(data, batch, torch.arange(B, device=data.x.device))
            post = gp.condition(
                sub.x,
                sub.n,
                point_noise=sub.pn,
                normal_noise=sub.nn,
                mask=sub.m,
                normal_mask=sub.nm,
                values=sub.y,
                normal_scale=sub.scale,
            )
            return post, keep
        g = COARSE_GROWTH
        first = self._level == 0
        gc = COARSE_FIRST_CELL_GROWTH if first else COARSE_DEEP_GROWTH
        go = COARSE_FIRST_OVERLAP_GROWTH if first else COARSE_DEEP_GROWTH
        gb = COARSE_FIRST_BLEND_GROWTH if first else COARSE_DEEP_GROWTH
        model = LocalGPIS(
            self.kernel,
            self.prior_mean,
            cell_size=gc * self.cell_size,
            overlap=go * self.overlap,
            blend=gb * self.blend,
            coarse_spacing=g * self.coarse_spacing,
            coarse_dense_max=self.coarse_dense_max,
        )
        model._cache = self._cache  # one byte budget for all levels
        model._level = self._level + 1
        return model._posterior(batch, sub), keep

    # ----------------------------------------------------------------------------------------
    def _assign(self, data: LocalData, start: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
        """(observation, cell) pairs of the unmasked observations from index ``start`` on.

        Returns:
            Flat observation indices into `(B * N)` `(R,)` and cell rows ``[object, j_1..j_d]``
            `(R, 1 + d)`.
        """
        B, N, d = data.x.shape
        m = data.m[:, start:]
        b_idx, i_idx = m.nonzero(as_tuple=True)
        i_idx = i_idx + start
        pts = data.x[b_idx, i_idx]
        k, cells = data_cells(pts, self.cell_size, self.blend, self.overlap)
        flat = b_idx[k] * N + i_idx[k]
        return flat, torch.cat([b_idx[k].unsqueeze(-1), cells], -1)

    def _cell_gp(self, data: LocalData, batch: torch.Size, obj: torch.Tensor, prior=None) -> GPIS:
        """A GPIS whose batch is the given cells' objects (hyperparameters gathered per cell).

        ``prior`` replaces the model's prior mean (the coarse level at the cells' points).
        """
        kernel = self.kernel
        B = data.x.shape[0]

        def per_cell(v):
            if not torch.is_tensor(v) or v.dim() == 0:
                return v
            return torch.broadcast_to(v.to(data.x.device), batch).reshape(B)[obj]

        if self.kernel.batch_shape != torch.Size():
            extra = {k: per_cell(v) for k, v in kernel.scale_free_hyper().items()}
            kernel = type(kernel)(
                length_scale=per_cell(kernel.length_scale),
                variance=per_cell(kernel.variance),
                **extra,
            )
        return GPIS(kernel, per_cell(self.prior_mean) if prior is None else prior)

    def _condition_cells(self, data: LocalData, batch: torch.Size, obj, idx, valid):
        """Condition cells given their observations' flat indices `(C, n)` (``valid`` mask)."""
        B, N, d = data.x.shape
        flat = idx.clamp_min(0)

        def g(t):
            if t is None:
                return None
            return t.reshape((B * N,) + t.shape[2:])[flat]

        nn = g(data.nn)
        kwargs = dict(
            normals=g(data.n),
            point_noise=g(data.pn),
            normal_noise=nn,
            mask=valid,
            normal_mask=None if data.n is None else g(data.nm) & valid,
            values=g(data.y),
            normal_scale=data.scale[obj],
        )
        prior = None if data.pv is None else _AtSites(g(data.pv), g(data.pg), data.x.shape[-1])
        return self._cell_gp(data, batch, obj, prior).condition(g(data.x), **kwargs)


class LocalPosterior(Potential):
    """The blended posterior of :class:`LocalGPIS`; a :class:`Potential`.

    Batch shape is the broadcast of the observations', the kernel's and the prior mean's
    leading dimensions, as for :class:`~torch_gpis.gp.gpis.Posterior`.

    Attributes:
        cell_counts: Observations (points) per expert `(num_cells,)`.
        groups: The experts' groups; each conditions on first use (see ``cache_bytes``).
        coarse: The coarse level, the experts' shared prior mean: a dense
            :class:`~torch_gpis.gp.gpis.Posterior` of batch `(B,)` (objects flattened), a
            :class:`LocalPosterior` or None (no coarse level, or every observation masked).
    """

    def __init__(self, model, batch, data, keys, cell_rows, cell_group, cell_slot, groups, coarse):
        self.model = model
        self.coarse = coarse  # the coarse level (the experts' prior mean) or None
        self._batch = batch
        self.data = data
        self.keys = keys  # (C,) sorted int64 keys of the built cells
        self.cell_rows = cell_rows  # (C, 1 + d): object and grid coordinates
        self.cell_group = cell_group  # (C,) which group posterior holds the cell
        self.cell_slot = cell_slot  # (C,) its batch index in that group
        self.groups = groups  # list of _Group

    # ----------------------------------------------------------------------------------------
    # construction
    @staticmethod
    def _encode(rows: torch.Tensor, base: torch.Tensor, span: torch.Tensor) -> torch.Tensor:
        """Integer keys of cell rows ``[object, j...]`` `(R, 1 + d)`; -1 if out of range."""
        rel = rows - base
        ok = ((rel >= 0) & (rel < span)).all(-1)
        strides = torch.cumprod(torch.cat([span.new_ones(1), span[1:].flip(0)]), 0).flip(0)
        return torch.where(ok, (rel * strides).sum(-1), -1)

    @classmethod
    def _build(
        cls, model: LocalGPIS, batch, data: LocalData, old: LocalPosterior | None, start, coarse
    ):
        """Assign observations to cells and condition the cells that need it.

        With ``old`` given, only cells that receive an observation from index ``start`` on are
        (re)conditioned; all other cells keep ``old``'s posteriors.
        """
        B, N, d = data.x.shape
        flat, rows = model._assign(data)
        if old is not None:
            _, new_rows = model._assign(data, start)
        dev = data.x.device
        if rows.shape[0] == 0:  # every observation masked: the prior everywhere
            base = torch.zeros(1 + d, dtype=torch.long, device=dev)
            span = torch.ones(1 + d, dtype=torch.long, device=dev)
        else:
            base = rows.amin(0)
            span = rows.amax(0) - base + 1
        if math.prod(span.tolist()) >= 2**62:
            raise InputDataError(
                "the observations span too many cells for 64-bit cell keys; pass a larger "
                "`cell_size` or fewer, nearer observations"
            )
        key = cls._encode(rows, base, span)
        keys, inv, counts = torch.unique(key, sorted=True, return_inverse=True, return_counts=True)
        C = keys.shape[0]
        cell_rows = torch.zeros(C, 1 + d, dtype=torch.long, device=dev)
        cell_rows[inv] = rows
        if old is not None:
            touched = torch.isin(keys, cls._encode(new_rows, base, span))
            old_keys = cls._encode(old.cell_rows, base, span)
            pos = torch.searchsorted(old_keys, keys).clamp_max(max(old_keys.shape[0] - 1, 0))
            found = (old_keys[pos] == keys) if old_keys.numel() else torch.zeros_like(touched)
            cell_group = torch.where(found, old.cell_group[pos], -1)
            cell_slot = torch.where(found, old.cell_slot[pos], -1)
            groups = list(old.groups)
            todo = touched.nonzero().squeeze(-1)
        else:
            cell_group = torch.full((C,), -1, dtype=torch.long, device=dev)
            cell_slot = torch.full((C,), -1, dtype=torch.long, device=dev)
            groups = []
            todo = torch.arange(C, device=dev)
        if todo.numel():
            # observations of each cell to build, sorted by cell: (cells, n) padded index
            order = torch.argsort(inv, stable=True)
            starts = torch.cumsum(counts, 0) - counts
            n_todo = counts[todo]
            srt = torch.argsort(n_todo, descending=True, stable=True)
            todo, n_todo = todo[srt], n_todo[srt]
            sizes = n_todo.tolist()
            rows_per_obs = 1 + (d if data.n is not None else 0)
            i = 0
            while i < len(sizes):
                nmax = sizes[i]
                j = i + 1
                cap = max(1, BUCKET_ELEMENTS // (rows_per_obs * nmax) ** 2)
                while j < len(sizes) and j - i < cap and sizes[j] >= PAD_RATIO * nmax:
                    j += 1
                cells = todo[i:j]
                ar = torch.arange(nmax, device=dev)
                valid = ar < counts[cells].unsqueeze(-1)
                pos = (starts[cells].unsqueeze(-1) + ar).clamp_max(order.shape[0] - 1)
                idx = torch.where(valid, flat[order[pos]], -1)
                obj = cell_rows[cells, 0]
                cell_group[cells] = len(groups)
                cell_slot[cells] = torch.arange(cells.shape[0], device=dev)
                groups.append(ExpertGroup(model, data, batch, cells, nmax, obj, idx, valid))
                i = j
        out = cls(model, batch, data, keys, cell_rows, cell_group, cell_slot, groups, coarse)
        out._base, out._span, out.cell_counts = base, span, counts
        return out

    # ----------------------------------------------------------------------------------------
    # the Potential protocol
    @property
    def dim(self) -> int:
        """The input dimension ``d``."""
        return self.data.x.shape[-1]

    @property
    def batch_shape(self) -> torch.Size:
        """Leading (batch) dimensions of the posterior."""
        return self._batch

    @property
    def dtype(self) -> torch.dtype:
        """Floating dtype of the observations."""
        return self.data.x.dtype

    @property
    def device(self) -> torch.device:
        """Device of the observations."""
        return self.data.x.device

    @property
    def num_cells(self) -> int:
        """Number of experts (cells with observations) over all objects."""
        return int(self.keys.shape[0])

    # ----------------------------------------------------------------------------------------
    # prediction
    def _check_query(self, x: torch.Tensor) -> torch.Tensor:
        check_floating("x", x)
        check_min_dim("x", x, 2, "(..., M, d)")
        if x.shape[-1] != self.dim:
            raise ShapeError(f"`x` must have shape (..., M, {self.dim}), got {tuple(x.shape)}")
        check_same_device_dtype("x", x, "the posterior's points", self.data.x)
        if not bool(torch.isfinite(x).all()):
            raise InputDataError("`x` holds NaN or inf")
        try:
            lead = broadcast_shapes(x.shape[:-2], self._batch)
        except ShapeError as exc:
            raise ShapeError(
                f"`x` of shape {tuple(x.shape)} does not broadcast to the batch shape "
                f"{tuple(self._batch)}"
            ) from exc
        if lead != self._batch:
            raise ShapeError(
                f"`x` has leading dims {tuple(x.shape[:-2])} beyond the batch shape "
                f"{tuple(self._batch)}"
            )
        return torch.broadcast_to(x, self._batch + x.shape[-2:])

    def _prior(self, x: torch.Tensor, order: int) -> list[torch.Tensor]:
        """Prior mean terms at ``x`` `(batch..., M, d)`: ``[m, grad m, hess m][: order + 1]``."""
        if self.coarse is not None:
            B = math.prod(self._batch)
            M, d = x.shape[-2:]
            out = _coarse_terms(self.coarse, x.reshape(B, M, d), order)
            return [t.reshape(self._batch + t.shape[1:]) for t in out]
        pm = self.model.prior_mean
        if isinstance(pm, Potential):
            out = (
                [pm.mean(x)]
                if order == 0
                else list(pm.mean_and_grad(x) if order == 1 else pm.mean_grad_hess(x))
            )
            return [torch.broadcast_to(t, x.shape[:-1] + t.shape[x.dim() - 1 :]) for t in out]
        if torch.is_tensor(pm):
            m = pm.to(device=x.device, dtype=x.dtype).reshape(pm.shape + (1,))
        else:
            m = torch.tensor(float(pm), device=x.device, dtype=x.dtype)
        d = x.shape[-1]
        out = [torch.broadcast_to(m, x.shape[:-1])]
        if order >= 1:
            out.append(x.new_zeros(()).expand(x.shape[:-1] + (d,)))
        if order >= 2:
            out.append(x.new_zeros(()).expand(x.shape[:-1] + (d, d)))
        return out

    def _pairs(self, x: torch.Tensor, order: int):
        """(query, cell) pairs with nonzero weight in a built cell, and the weights' terms."""
        B = math.prod(self._batch)
        M, d = x.shape[-2:]
        xf = x.reshape(B * M, d)
        cells, w = query_cells(xf, self.model.cell_size, self.model.blend, order)
        obj = torch.arange(B, device=x.device).repeat_interleave(M)
        K = cells.shape[1]
        rows = torch.cat([obj[:, None, None].expand(B * M, K, 1), cells], -1)
        key = self._encode(rows.reshape(-1, 1 + d), self._base, self._span)
        pos = torch.searchsorted(self.keys, key).clamp_max(max(self.keys.shape[0] - 1, 0))
        hit = (key >= 0) & (w[0].reshape(-1) > 0)
        if self.keys.numel():
            hit = hit & (self.keys[pos] == key)
        else:
            hit = torch.zeros_like(hit)
        p = hit.nonzero().squeeze(-1)
        q = torch.div(p, K, rounding_mode="floor")
        terms = [t.reshape((B * M * K,) + t.shape[2:])[p] for t in w]
        return xf, q, pos[p], terms

    def _expert_terms(self, xf, q, cell, order: int, variance: bool = False):
        """Each pair's expert mean terms (or variance) at its query, gathered from the groups."""
        d = xf.shape[-1]
        P = q.shape[0]
        if variance:
            outs = [xf.new_empty(P)]
        else:
            outs = [xf.new_empty(P)] + [xf.new_empty((P,) + (d,) * k) for k in range(1, order + 1)]
        # the pairs sorted by group once (a mask per group would cost groups x pairs)
        grp = self.cell_group[cell]
        by_group = torch.argsort(grp, stable=True)
        ends = torch.cumsum(torch.bincount(grp, minlength=len(self.groups)), 0).tolist()
        for gi, group in enumerate(self.groups):
            sel = by_group[(ends[gi - 1] if gi else 0) : ends[gi]]
            if sel.numel() == 0:
                continue
            cells, nmax = group.cells, group.nmax
            if variance:
                post = group.posterior()
            else:
                kern, *term = group.mean_weights()
            slot = self.cell_slot[cell[sel]]
            srt = torch.argsort(slot, stable=True)
            sel, slot = sel[srt], slot[srt]
            Cg = cells.shape[0]
            cnt = torch.bincount(slot, minlength=Cg)
            first = torch.cumsum(cnt, 0) - cnt
            rank = torch.arange(sel.shape[0], device=xf.device) - first[slot]
            mmax = int(cnt.max())
            n_obs = nmax * (1 + d)
            step = max(1, QUERY_ELEMENTS // max(1, Cg * n_obs))
            for s in range(0, mmax, step):
                e = min(mmax, s + step)
                inch = (rank >= s) & (rank < e)
                ps = sel[inch]
                sl, rk = slot[inch], rank[inch] - s
                xq = xf.new_zeros(Cg, e - s, d)
                xq[sl, rk] = xf[q[ps]]
                if variance:  # (the dense variance without its mean: no prior evaluated)
                    prior = post.kernel.prior_variance(xq)
                    v = post._explained(post._cross(xq, None)).square().sum(-1)
                    res = [(prior.reshape(prior.shape + (1,)) - v).clamp_min(0.0)]
                else:  # the expert's data term: its mean minus its (the shared) prior mean
                    res = kern.mean_terms(xq, *term, order)
                for o, r in zip(outs, res, strict=True):
                    o[ps] = r[sl, rk]
        return outs

    def _blend(self, x: torch.Tensor, order: int) -> list[torch.Tensor]:
        x = self._check_query(x)
        M, d = x.shape[-2:]
        prior = self._prior(x, order)
        xf, q, cell, w = self._pairs(x, order)
        fe = self._expert_terms(xf, q, cell, order)
        r = fe  # the experts' departures from the shared prior mean
        QM = xf.shape[0]
        out = []
        f = torch.zeros(QM, dtype=x.dtype, device=x.device).index_add(0, q, w[0] * r[0])
        out.append(f)
        if order >= 1:
            g = w[1] * r[0].unsqueeze(-1) + w[0].unsqueeze(-1) * r[1]
            out.append(torch.zeros(QM, d, dtype=x.dtype, device=x.device).index_add(0, q, g))
        if order >= 2:
            gw, gr = w[1], r[1]
            h = (
                w[2] * r[0][:, None, None]
                + gw.unsqueeze(-1) * gr.unsqueeze(-2)
                + gr.unsqueeze(-1) * gw.unsqueeze(-2)
                + w[0][:, None, None] * r[2]
            )
            out.append(torch.zeros(QM, d, d, dtype=x.dtype, device=x.device).index_add(0, q, h))
        shape = self._batch + (M,)
        return [p + o.reshape(shape + o.shape[1:]) for p, o in zip(prior, out, strict=True)]

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """Blended posterior mean `(..., M)` at queries `(..., M, d)`."""
        return self._blend(x, 0)[0]

    def mean_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean `(..., M)` and its exact gradient `(..., M, d)`."""
        f, g = self._blend(x, 1)
        return f, g

    def mean_grad_hess(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Mean `(..., M)`, gradient `(..., M, d)` and Hessian `(..., M, d, d)` (analytic)."""
        f, g, h = self._blend(x, 2)
        return f, g, h

    def variance(self, x: torch.Tensor) -> torch.Tensor:
        """Posterior variance `(..., M)`: the experts' blend, capped by the coarse level's.

        Both are variances given subsets of the observations, hence upper bounds of the dense
        posterior's; far from all data the prior variance.
        """
        x = self._check_query(x)
        M = x.shape[-2]
        xf, q, cell, w = self._pairs(x, 0)
        (ve,) = self._expert_terms(xf, q, cell, 0, variance=True)
        B = math.prod(self._batch)
        prior = self.model.kernel.prior_variance(x)
        prior = torch.broadcast_to(prior, self._batch).reshape(B).repeat_interleave(M)
        v = prior.index_add(0, q, w[0] * (ve - prior[q])).reshape(self._batch + (M,))
        if self.coarse is not None:
            # each is the exact variance given a subset of the data, so each bounds the dense
            # variance from above: the smaller is the better bound (the experts' near the data,
            # the coarse level's beyond the experts' data)
            xc = x.reshape(B, M, self.dim)
            if isinstance(self.coarse, LocalPosterior):
                xc = xc.reshape(self.coarse.batch_shape + (M, self.dim))
            v = torch.minimum(v, self.coarse.variance(xc).reshape(v.shape))
        return v

    # ----------------------------------------------------------------------------------------
    def update(
        self, points: torch.Tensor, normals: torch.Tensor | None = None, **kwargs
    ) -> LocalPosterior:
        """A new posterior with more observations; only the cells they fall in are rebuilt.

        Args:
            points: New points `(..., K, d)` (leading dims broadcast to the batch shape).
            normals: New normals `(..., K, d)`; required iff the posterior has normals.
            **kwargs: Same keywords as :meth:`LocalGPIS.condition` (noise, masks, values, scale;
                ``normal_scale`` must not change).

        Returns:
            The updated :class:`LocalPosterior`; ``self`` is unchanged.
        """
        if points.shape[-1:] != (self.dim,):
            raise ShapeError(f"`points` must have d={self.dim}, got shape {tuple(points.shape)}")
        check_same_device_dtype("points", points, "the posterior's points", self.data.x)
        if "normal_scale" in kwargs:
            raise ShapeError("`normal_scale` is fixed at condition time; it cannot change")
        if normals is not None and self.data.n is None:
            raise ShapeError(
                "`normals` given in an update of a posterior conditioned without normals"
            )
        kwargs = update_kwargs(kwargs)
        if normals is None and self.data.n is not None:
            # value-only observations (free space) in a posterior with normals: rows whose
            # normal is masked out
            normals = torch.zeros_like(points)
            normals[..., 0] = 1.0
            kwargs["normal_mask"] = torch.zeros(
                points.shape[:-1], dtype=torch.bool, device=points.device
            )
        _, new = prepare(points, normals, batch=self._batch, **kwargs)
        new.scale = self.data.scale
        new.pv, new.pg = _prior_at(self.model.prior_mean, self.coarse, new, self._batch)
        data = self.data.cat(new)
        return LocalPosterior._build(
            self.model, self._batch, data, self, self.data.x.shape[1], self.coarse
        )


def _coarse_terms(coarse, x: torch.Tensor, order: int) -> list[torch.Tensor]:
    """The coarse level's mean terms at per-object queries `(B, M, d)`, each `(B, M, ...)`."""
    B, M, d = x.shape
    if isinstance(coarse, LocalPosterior):
        x = x.reshape(coarse.batch_shape + (M, d))
    if order == 0:
        out = [coarse.mean(x)]
    elif order == 1:
        out = list(coarse.mean_and_grad(x))
    else:
        out = list(coarse.mean_grad_hess(x))
    return [t.reshape((B, M) + (d,) * k) for k, t in enumerate(out)]


def _prior_at(prior_mean, coarse, data: LocalData, batch: torch.Size):
    """The experts' prior mean `(B, N)` and, with normals, gradient `(B, N, d)` at the sites.

    The coarse level's, else a Potential prior mean's, else None (a constant prior mean).
    """
    if coarse is None and not isinstance(prior_mean, Potential):
        return None, None
    x = torch.where(data.m.unsqueeze(-1), data.x, 0.0)  # masked sites may hold NaN
    order = 0 if data.n is None else 1
    if coarse is not None:
        out = _coarse_terms(coarse, x, order)
    else:
        B, N, d = x.shape
        xb = x.reshape(batch + (N, d))
        out = [prior_mean.mean(xb)] if order == 0 else list(prior_mean.mean_and_grad(xb))
        lead = xb.shape[:-1]
        out = [torch.broadcast_to(t, lead + t.shape[len(lead) :]) for t in out]
        out = [t.reshape((B, N) + t.shape[len(lead) :]) for t in out]
    return out[0], (out[1] if len(out) > 1 else None)


class _AtSites(Potential):
    """A prior mean known only at one set of sites: the coarse level at a group's observations.

    The local experts evaluate their prior mean only where they condition (their predictions
    take the data term alone and the blend adds the coarse level once per query).
    """

    def __init__(self, v: torch.Tensor, g: torch.Tensor | None, d: int):
        self.v, self.g, self.d = v, g, d

    @property
    def dim(self) -> int:
        return self.d

    @property
    def batch_shape(self) -> torch.Size:
        return self.v.shape[:-1]

    @property
    def dtype(self) -> torch.dtype:
        return self.v.dtype

    @property
    def device(self) -> torch.device:
        return self.v.device

    def _check(self, x: torch.Tensor) -> None:
        if x.shape[:-1] != self.v.shape:
            raise ShapeError("the coarse prior is known at the experts' observations only")

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x)
        return self.v

    def mean_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self._check(x)
        return self.v, self.g

    def mean_grad_hess(self, x: torch.Tensor):
        raise ShapeError("the coarse prior has no Hessian at the experts' observations")
