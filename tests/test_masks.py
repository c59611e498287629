"""Tests of torch_gpis._masks: the real entries of a padded batch first, in their order."""

from __future__ import annotations

import torch

from torch_gpis._masks import true_first


def test_true_entries_come_first_each_kind_in_its_order():
    mask = torch.tensor([[False, True, False, True, True], [True, False, False, False, True]])
    idx = true_first(mask)
    assert idx.tolist() == [[1, 3, 4, 0, 2], [0, 4, 1, 2, 3]]
    # the first count of each row are exactly its real entries
    for row, m in zip(idx, mask, strict=True):
        n = int(m.sum())
        assert m[row[:n]].all() and not m[row[n:]].any()


def test_leading_batch_dimensions_and_an_empty_last_dimension():
    mask = torch.rand(2, 3, 7, generator=torch.Generator().manual_seed(0)) > 0.5
    idx = true_first(mask)
    assert idx.shape == mask.shape
    taken = torch.gather(mask, -1, idx)
    # within each row the True entries form a prefix
    assert (taken.int().diff(dim=-1) <= 0).all()
    assert true_first(torch.zeros(4, 0, dtype=torch.bool)).shape == (4, 0)
