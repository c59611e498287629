import math

import pytest
import torch
import trimesh

from tests.helpers import gen
from torch_gpis.errors import InputDataError
from torch_gpis.geometry import grid_points
from torch_gpis.geometry.mesh import (
    contours,
    load_pybullet_mesh,
    marching_cubes,
    mesh_contains,
    project_to_surface,
    sample_mesh_surface,
    sample_potential_surface,
    save_mesh,
)
from torch_gpis.shapes import Box, Cylinder, RandomShape, Sphere

F64 = torch.float64


def test_marching_cubes_sphere_batched_closed_outward_and_on_surface():
    centers = torch.tensor([[0.0, 0.0, 0.0], [0.02, -0.01, 0.0]], dtype=F64)
    radii = torch.tensor([0.05, 0.04], dtype=F64)
    s = Sphere(centers, radii)
    meshes = marching_cubes(s, -0.1, 0.1, 40, dtype=F64)
    raw = marching_cubes(s, -0.1, 0.1, 40, project=0, dtype=F64)
    assert len(meshes) == 2
    step = 0.2 / 39
    for b, (m, m0) in enumerate(zip(meshes, raw, strict=True)):
        assert m.is_watertight
        v_true = 4 / 3 * math.pi * float(radii[b]) ** 3
        assert abs(m.volume - v_true) / v_true < 0.01  # positive: faces point outward
        sd = s.signed_distance(torch.as_tensor(m.vertices)[None].expand(2, -1, -1))[b]
        assert float(sd.abs().max()) < 1e-10  # projected onto f = 0
        sd0 = s.signed_distance(torch.as_tensor(m0.vertices)[None].expand(2, -1, -1))[b]
        assert 1e-6 < float(sd0.abs().max()) < step / 4  # linear interpolation only
    # One object at a time gives the same meshes.
    one = marching_cubes(Sphere(centers[1], radii[1]), -0.1, 0.1, 40, dtype=F64)
    torch.testing.assert_close(torch.as_tensor(one.vertices), torch.as_tensor(meshes[1].vertices))


def test_marching_cubes_closes_objects_cut_by_the_grid_and_exports(tmp_path):
    cyl = Cylinder(torch.zeros(3, dtype=F64), 0.04, 0.2)  # taller than the grid
    m = marching_cubes(cyl, -0.05, 0.05, 24, dtype=F64)
    assert m.is_watertight
    path = tmp_path / "can.obj"
    save_mesh(m, path)
    back = trimesh.load(path, force="mesh")
    assert back.is_watertight
    assert abs(back.volume - m.volume) < 1e-9
    with pytest.raises(InputDataError, match="no zero crossing"):
        marching_cubes(Sphere(torch.full((3,), 5.0, dtype=F64), 0.1), -0.1, 0.1, 8, dtype=F64)


def test_contours_2d_lie_on_the_zero_set():
    b = Box(torch.zeros(2, dtype=F64), torch.tensor([0.05, 0.03], dtype=F64), yaw=0.4)
    cs = contours(b, -0.1, 0.1, 80, dtype=F64)
    assert len(cs) == 1 and cs[0].shape[-1] == 2
    torch.testing.assert_close(cs[0][0], cs[0][-1])  # closed
    torch.testing.assert_close(
        b.mean(cs[0]), torch.zeros(len(cs[0]), dtype=F64), atol=1e-12, rtol=0
    )
    two = Sphere(torch.tensor([[0.5, 0.0], [-0.5, 0.0]], dtype=F64), 0.2)
    assert [len(c) for c in contours(two, -1.0, 1.0, 60, dtype=F64)] == [1, 1]


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_sample_potential_surface_sphere(dim):
    c = torch.tensor([0.01, -0.02, 0.015][:dim], dtype=F64)
    s = Sphere(c, 0.05)
    p, n = sample_potential_surface(
        s,
        2000,
        -0.1,
        0.1,
        dim=dim,
        generator=gen(0),
        dtype=F64,
        resolution=32 if dim == 3 else None,
    )
    assert p.shape == (2000, dim) and n.shape == (2000, dim)
    torch.testing.assert_close(
        s.signed_distance(p), torch.zeros(2000, dtype=F64), atol=1e-10, rtol=0
    )
    torch.testing.assert_close(n, (p - c) / 0.05)
    # Uniform on the sphere: the mean of the normals is ~0 (std 1/sqrt(n d) per axis).
    assert float(n.mean(0).abs().max()) < 4 / math.sqrt(2000 * dim) + (0.05 if dim == 1 else 0)


def test_sample_potential_surface_batched_random_shapes():
    rs = RandomShape(3, 2, 0.3, num_features=256, generator=gen(1), dtype=F64)
    p, n = sample_potential_surface(rs, 100, -1.0, 1.0, dim=2, generator=gen(2), dtype=F64)
    assert p.shape == (3, 100, 2)
    f, g = rs.mean_and_grad(p)
    torch.testing.assert_close(f, torch.zeros_like(f), atol=1e-9, rtol=0)
    torch.testing.assert_close(n, g / g.norm(dim=-1, keepdim=True))


def test_project_to_surface():
    s = Sphere(torch.zeros(3, dtype=F64), 0.05)
    x = torch.tensor([[0.07, 0.0, 0.0], [0.0, 0.03, 0.01]], dtype=F64)
    y = project_to_surface(s, x, steps=6)
    torch.testing.assert_close(s.signed_distance(y), torch.zeros(2, dtype=F64), atol=1e-12, rtol=0)
    torch.testing.assert_close(y / y.norm(dim=-1, keepdim=True), x / x.norm(dim=-1, keepdim=True))


def test_mesh_sampling_and_inside_test():
    ico = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    p, n = sample_mesh_surface(ico, 500, generator=gen(3), dtype=F64)
    r = p.norm(dim=-1)
    assert float(r.max()) <= 0.05 + 1e-12 and float(r.min()) > 0.049  # on the facets
    assert bool(((n * p).sum(-1) > 0).all())  # outward
    pb, nb = sample_mesh_surface([ico, ico], 10, generator=gen(3), dtype=F64)
    assert pb.shape == (2, 10, 3)
    # Inside test against the analytic ball away from the facets, batched points.
    x = torch.randn(2, 1500, 3, generator=gen(4), dtype=F64) * 0.04
    ins = mesh_contains(ico, x)
    rad = x.norm(dim=-1)
    assert bool(ins[rad < 0.049].all()) and not bool(ins[rad > 0.05].any())
    # A grid (shared columns) gives the box volume exactly.
    box = trimesh.creation.box(extents=(0.1, 0.06, 0.04))
    pts, _, cell = grid_points(-0.06, 0.06, 24, dim=3, dtype=F64)
    vol = mesh_contains(box, pts).sum() * cell
    # The faces fall between cell centres, so the count is exact.
    torch.testing.assert_close(vol, torch.tensor(0.1 * 0.06 * 0.04, dtype=F64), rtol=1e-12, atol=0)
    broken = box.copy()
    broken.update_faces(torch.arange(len(broken.faces)).numpy() > 0)
    with pytest.raises(InputDataError, match="watertight"):
        mesh_contains(broken, pts)


@pytest.mark.parametrize("name", ["duck", "bunny"])
def test_load_pybullet_meshes(name):
    m = load_pybullet_mesh(name, size=0.12)
    assert m.is_watertight
    assert abs(float(m.extents.max()) - 0.12) < 1e-12
    torch.testing.assert_close(
        torch.as_tensor(m.bounds.mean(0)), torch.zeros(3, dtype=F64), atol=1e-12, rtol=0
    )
    pts, _, cell = grid_points(-0.065, 0.065, 26, dim=3, dtype=F64)
    vol = float(mesh_contains(m, pts).sum() * cell)
    assert abs(vol - m.volume) / m.volume < 0.1
    with pytest.raises(InputDataError, match="name"):
        load_pybullet_mesh("no_such_mesh")


def test_float32_marching_cubes_and_sampling():
    s = Sphere(torch.zeros(3), 0.05)
    m = marching_cubes(s, -0.1, 0.1, 32, dtype=torch.float32)
    assert m.is_watertight
    assert abs(m.volume - 4 / 3 * math.pi * 0.05**3) / (4 / 3 * math.pi * 0.05**3) < 0.01
    p, n = sample_potential_surface(s, 100, -0.1, 0.1, resolution=24, dtype=torch.float32)
    assert p.dtype == torch.float32
    torch.testing.assert_close(s.signed_distance(p), torch.zeros(100), atol=1e-6, rtol=0)
