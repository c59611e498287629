import math

import pytest
import torch
import trimesh

from tests.helpers import gen
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.geometry import (
    chamfer_distance,
    grid_points,
    iou,
    similarity,
    similarity_from_inside,
    volume,
)
from torch_gpis.shapes import Box, Sphere

F64 = torch.float64


def _lens_area(r: float, delta: float) -> float:
    """Intersection area of two disks of radius r whose centres are delta apart."""
    if delta >= 2 * r:
        return 0.0
    return 2 * r * r * math.acos(delta / (2 * r)) - 0.5 * delta * math.sqrt(4 * r * r - delta**2)


def test_similarity_and_iou_of_offset_disks_batched():
    r, offsets = 0.3, [0.0, 0.1, 0.3, 0.5, 0.7]
    truth = Sphere(torch.zeros(2, dtype=F64), r)
    centers = torch.tensor([[d, 0.0] for d in offsets], dtype=F64)
    est = Sphere(centers, torch.full((5,), r, dtype=F64))
    # 256^2 cells of 7.8 mm: the counted areas are good to ~0.3 %.
    sim = similarity(est, truth, -1.0, 1.0, 256, dim=2, dtype=F64)
    jac = iou(est, truth, -1.0, 1.0, 256, dim=2, dtype=F64)
    area = math.pi * r * r
    lens = torch.tensor([_lens_area(r, d) for d in offsets], dtype=F64)
    # (|E & T| - |E \ T|) / |T| = (2 I - A) / A: 1, ..., 0 at I = A/2, -1 when disjoint.
    torch.testing.assert_close(sim, (2 * lens - area) / area, atol=6e-3, rtol=0)
    torch.testing.assert_close(jac, lens / (2 * area - lens), atol=4e-3, rtol=0)
    assert float(sim[0]) == 1.0 and float(sim[-1]) == -1.0
    # A batch equals the loop over its members.
    for b in (1, 3):
        one = Sphere(centers[b], r)
        torch.testing.assert_close(similarity(one, truth, -1.0, 1.0, 256, dim=2, dtype=F64), sim[b])


def test_similarity_exact_in_1d_and_identity_in_4d():
    truth = Box(torch.zeros(1, dtype=F64), torch.tensor([0.3], dtype=F64), rounding=1e-6)
    est = Box(torch.tensor([0.2], dtype=F64), torch.tensor([0.3], dtype=F64), rounding=1e-6)
    # E & T = [-0.1, 0.3] (0.4), E \ T = (0.3, 0.5] (0.2), |T| = 0.6 -> 1/3; 1000 cells of 2 mm.
    sim = similarity(est, truth, -1.0, 1.0, 1000, dim=1, dtype=F64)
    torch.testing.assert_close(sim, torch.tensor(1 / 3, dtype=F64), atol=1e-12, rtol=0)
    b4 = Box(torch.zeros(4, dtype=F64), torch.full((4,), 0.3, dtype=F64))
    torch.testing.assert_close(
        similarity(b4, b4, -0.5, 0.5, 10, dim=4, dtype=F64), torch.tensor(1.0, dtype=F64)
    )


def test_similarity_edge_cases():
    truth = Sphere(torch.zeros(2, dtype=F64), 0.3)
    empty = Sphere(torch.tensor([5.0, 5.0], dtype=F64), 0.1)  # off the grid
    torch.testing.assert_close(
        similarity(empty, truth, -1.0, 1.0, 50, dim=2, dtype=F64), torch.tensor(0.0, dtype=F64)
    )
    big = Sphere(torch.zeros(2, dtype=F64), 0.6)  # 4x the area, all of T inside: 1 - 3 = -2
    sim = similarity(big, truth, -1.0, 1.0, 400, dim=2, dtype=F64)
    torch.testing.assert_close(sim, torch.tensor(-2.0, dtype=F64), atol=0.02, rtol=0)
    with pytest.raises(InputDataError, match="true object is empty"):
        similarity(truth, empty, -1.0, 1.0, 50, dim=2, dtype=F64)
    with pytest.raises(InputDataError, match="high"):
        similarity(truth, truth, 1.0, -1.0, 50, dim=2, dtype=F64)
    with pytest.raises(ShapeError, match="dim"):
        similarity(truth, truth, -1.0, 1.0, 50)
    with pytest.raises(InputDataError, match="resolution"):
        similarity(truth, truth, -1.0, 1.0, 1, dim=2, dtype=F64)
    with pytest.raises(InputDataError, match="NaN"):
        similarity(
            lambda x: torch.full(x.shape[:-1], float("nan"), dtype=F64),
            truth,
            -1.0,
            1.0,
            10,
            dim=2,
            dtype=F64,
        )
    # From masks directly.
    e = torch.tensor([[True, True, False, False]])
    t = torch.tensor([[True, False, True, False]])
    torch.testing.assert_close(similarity_from_inside(e, t), torch.tensor([0.0]))


def test_grid_points_and_volume():
    pts, res, cell = grid_points(torch.tensor([0.0, -1.0]), torch.tensor([1.0, 1.0]), (2, 4))
    assert res == (2, 4) and pts.shape == (8, 2)
    torch.testing.assert_close(cell, torch.tensor(0.25))
    torch.testing.assert_close(pts[:4, 1], torch.tensor([-0.75, -0.25, 0.25, 0.75]))
    # Batched bounds give batched grids.
    lo = torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=F64)
    pts_b, _, cell_b = grid_points(lo, lo + 2, 3)
    assert pts_b.shape == (2, 9, 2) and cell_b.shape == (2,)
    s = Sphere(torch.zeros(3, dtype=F64), 0.05)
    v = volume(s, -0.06, 0.06, 64, dim=3, dtype=F64)
    torch.testing.assert_close(
        v, torch.tensor(4 / 3 * math.pi * 0.05**3, dtype=F64), rtol=5e-3, atol=0
    )


def test_similarity_against_a_mesh_truth():
    box_mesh = trimesh.creation.box(extents=(0.1, 0.06, 0.04))
    box = Box(torch.zeros(3, dtype=F64), torch.tensor([0.05, 0.03, 0.02], dtype=F64), rounding=1e-4)
    sim = similarity(box, box_mesh, -0.06, 0.06, 48, dim=3, dtype=F64)
    assert float(sim) > 0.99
    broken = box_mesh.copy()
    broken.update_faces(torch.arange(len(broken.faces)).numpy() > 0)  # drop one face
    with pytest.raises(InputDataError, match="watertight"):
        similarity(box, broken, -0.06, 0.06, 16, dim=3, dtype=F64)


def test_chamfer_distance_known_values_masks_and_batching():
    a = torch.tensor([[[0.0]], [[0.0]]], dtype=F64)
    b = torch.tensor([[[1.0], [2.0]], [[3.0], [99.0]]], dtype=F64)
    mask_b = torch.tensor([[True, True], [True, False]])
    # a -> b: 1, b -> a: (1 + 2) / 2 -> 1.25; second member: 3 and 3 -> 3 (padding ignored).
    cd = chamfer_distance(a, b, mask_b=mask_b)
    torch.testing.assert_close(cd, torch.tensor([1.25, 3.0], dtype=F64))
    torch.testing.assert_close(
        chamfer_distance(a, b, mask_b=mask_b, squared=True),
        torch.tensor([0.5 * (1 + 2.5), 9.0], dtype=F64),
    )
    x = torch.randn(3, 50, 3, generator=gen(0), dtype=F64)
    y = torch.randn(3, 70, 3, generator=gen(1), dtype=F64)
    cd = chamfer_distance(x, y)
    torch.testing.assert_close(chamfer_distance(x, y, chunk=7), cd)
    for i in range(3):
        d = torch.cdist(x[i], y[i])
        ref = 0.5 * (d.min(1).values.mean() + d.min(0).values.mean())
        torch.testing.assert_close(cd[i], ref)
    with pytest.raises(InputDataError, match="NaN"):
        chamfer_distance(x, torch.full_like(y, float("nan")))
    with pytest.raises(ShapeError, match="share d"):
        chamfer_distance(x, y[..., :2])


def test_chamfer_between_concentric_sphere_surfaces():
    inner, outer = Sphere(torch.zeros(3, dtype=F64), 0.05), Sphere(torch.zeros(3, dtype=F64), 0.06)
    p, _ = inner.sample_surface(3000, generator=gen(2))
    q, _ = outer.sample_surface(3000, generator=gen(3))
    cd = chamfer_distance(p, q)
    # Every nearest distance is >= 1 cm and, with dense samples, only slightly more.
    assert 0.01 <= float(cd) < 0.0112


def test_grid_dtype_follows_the_potentials():
    s64 = Sphere(torch.zeros(2, dtype=F64), 0.3)
    v = volume(s64, -1.0, 1.0, 64, dim=2)
    assert v.dtype == F64
    s32 = Sphere(torch.zeros(2), 0.3)
    assert similarity(s32, s32, -1.0, 1.0, 16, dim=2).dtype == torch.float32


def test_batched_bounds_follow_each_object():
    centers = torch.tensor([[0.0, 0.0], [3.0, -2.0]], dtype=F64)
    s = Sphere(centers, torch.tensor([0.3, 0.3], dtype=F64))
    v = volume(s, centers - 0.5, centers + 0.5, 128)
    torch.testing.assert_close(v[0], v[1])  # same shape, each in its own box
    torch.testing.assert_close(v[0], torch.tensor(math.pi * 0.09, dtype=F64), rtol=5e-3, atol=0)
    # A shared box misses the second object entirely.
    with pytest.raises(InputDataError, match="1 batch"):
        similarity(s, s, -0.5, 0.5, 32, dim=2)
