"""Lazily conditioned groups of local experts and the byte budget on their Cholesky factors.

The factors (needed by the variance and by updates) are kept under a byte budget; the mean's
weights, ``O(n)`` per expert, are kept for good, so predicting the mean conditions every expert
at most once however many calls follow.
"""

from __future__ import annotations

import weakref
from collections import OrderedDict


class ExpertGroup:
    """Cells conditioned together: a padded batch whose posterior is built on first use.

    Attributes:
        cells: Cell ids `(C_g,)` in the posterior that made the group; ``nmax`` its padded size;
            ``obj`` `(C_g,)` each cell's object; ``idx`` `(C_g, nmax)` flat observation indices
            into ``data`` (-1 padding) and ``valid`` their mask; ``post`` the cached posterior.
    """

    def __init__(self, model, data, batch, cells, nmax, obj, idx, valid):
        self.model, self.data, self.batch = model, data, batch
        self.cells, self.nmax, self.obj, self.idx, self.valid = cells, nmax, obj, idx, valid
        rows = nmax * (1 + (data.x.shape[-1] if data.n is not None else 0))
        self.nbytes = cells.shape[0] * rows * rows * data.x.element_size()
        self.post = None
        # the mean's weights (kernel, sites, value and gradient weights): kept for good once
        # conditioned (a few numbers per observation), so the mean never conditions again
        self.weights = None

    def posterior(self):
        """The group's batched dense posterior (conditioned now if not cached)."""
        if self.post is None:
            post = self.model._condition_cells(
                self.data, self.batch, self.obj, self.idx, self.valid
            )
            self.weights = (post.kernel, *post._term)
            self.model._cache.add(self, post)
            return post
        self.model._cache.touch(self)
        return self.post

    def mean_weights(self):
        """``(kernel, sites, value weights, gradient weights)`` of the group's posterior mean."""
        if self.weights is None:
            self.posterior()
        return self.weights


class FactorCache:
    """Least-recently-used bound on the bytes of cached Cholesky factors (weakly referenced)."""

    def __init__(self, budget: int | None):
        self.budget = budget
        self.used = 0
        self.lru: OrderedDict[int, tuple[weakref.ref, int]] = OrderedDict()

    def touch(self, g: ExpertGroup) -> None:
        """Mark ``g`` as the most recently used."""
        if id(g) in self.lru:
            self.lru.move_to_end(id(g))

    def add(self, g: ExpertGroup, post) -> None:
        """Keep ``post`` as ``g``'s posterior, dropping the least recently used over budget."""
        if self.budget is not None and g.nbytes > self.budget:
            return  # larger than the whole budget: used once, not kept
        g.post = post
        key = id(g)
        self.lru[key] = (weakref.ref(g, lambda _: self._gone(key)), g.nbytes)
        self.used += g.nbytes
        while self.budget is not None and self.used > self.budget and len(self.lru) > 1:
            k, (ref, nb) = self.lru.popitem(last=False)
            self.used -= nb
            old = ref()
            if old is not None:
                old.post = None

    def _gone(self, k: int) -> None:
        entry = self.lru.pop(k, None)
        if entry is not None:
            self.used -= entry[1]
