"""Tests of the parametric fits, the combinators and the class-free camera GP's pieces."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("pybullet")

from tests.helpers import gen  # noqa: E402
from torch_gpis.shapes import Box, Cylinder, Sphere  # noqa: E402
from torch_gpis.shapes.combinators import (  # noqa: E402
    ConcatPotential,
    OffsetPotential,
    concat_shapes,
    inflate,
)
from torch_gpis.sim.camera_gp import mirror_completion, voxel_subsample  # noqa: E402
from torch_gpis.sim.perception import fit_parametric  # noqa: E402

EYE = torch.tensor([1.25, 0.55, 0.6], dtype=torch.float64)
D = torch.float64


def seen(shape, n=3000, noise=1e-3, seed=0):
    """Surface points facing the camera at EYE, with isotropic noise (a one-sided view)."""
    p, nrm = shape.sample_surface(n, generator=gen(seed))
    p, nrm = p.reshape(-1, 3), nrm.reshape(-1, 3)
    keep = ((EYE - p) * nrm).sum(-1) > 0
    p, nrm = p[keep], nrm[keep]
    return p + noise * torch.randn(p.shape, generator=gen(seed + 1), dtype=D), nrm


def test_fit_box_recovers_pose_and_size():
    true = Box(torch.tensor([0.52, -0.08, 0.05], dtype=D), torch.tensor([0.03, 0.025, 0.05],
               dtype=D), yaw=torch.tensor(0.4, dtype=D))  # fmt: skip
    p, n = seen(true)
    fit = fit_parametric("box", p, n, table_height=0.0)
    torch.testing.assert_close(fit.center[0], true.center, atol=4e-3, rtol=0)
    torch.testing.assert_close(fit.half_extents[0], true.half_extents, atol=4e-3, rtol=0)
    torch.testing.assert_close(fit.yaw[0], true.yaw, atol=0.05, rtol=0)


def test_fit_cylinder_and_ball_on_the_table():
    can = Cylinder(torch.tensor([0.6, 0.1, 0.06], dtype=D), 0.035, 0.06)
    p, n = seen(can)
    fit = fit_parametric("cylinder", p, n, table_height=0.0)
    torch.testing.assert_close(fit.center[0], can.center, atol=3e-3, rtol=0)
    torch.testing.assert_close(fit.radius[0], torch.tensor(0.035, dtype=D), atol=2e-3, rtol=0)
    ball = Sphere(torch.tensor([0.47, -0.12, 0.04], dtype=D), 0.04)
    p, n = seen(ball)
    fit = fit_parametric("ball", p, n, table_height=0.0)
    torch.testing.assert_close(fit.center[0], ball.center, atol=2e-3, rtol=0)
    torch.testing.assert_close(fit.radius[0], torch.tensor(0.04, dtype=D), atol=2e-3, rtol=0)


def test_inflate_moves_the_surface():
    # A point 1 cm outside the +x face of the box sits on the 1 cm inflated box.
    big = inflate(Box(torch.tensor([[0.5, 0.0, 0.05]], dtype=D),
                      torch.tensor([[0.03, 0.02, 0.05]], dtype=D)), 0.01)  # fmt: skip
    x = torch.tensor([[[0.54, 0.0, 0.05], [0.5, 0.0, 0.11]]], dtype=D)
    torch.testing.assert_close(big.signed_distance(x), torch.zeros(1, 2, dtype=D), atol=1e-12,
                               rtol=0)  # fmt: skip


def test_concat_potential_equals_its_parts():
    a = Sphere(torch.tensor([[0.5, 0.0, 0.04]], dtype=D), 0.04)
    b = Box(torch.tensor([[0.6, 0.1, 0.05]], dtype=D), torch.tensor([[0.03, 0.02, 0.05]], dtype=D),
            yaw=torch.tensor([0.2], dtype=D))  # fmt: skip
    c = Sphere(torch.tensor([[0.45, -0.1, 0.03]], dtype=D), 0.03)
    both = concat_shapes([a, b, c])  # interleaved classes: one batched part per class
    assert isinstance(both, ConcatPotential) and both.batch_shape == (3,)
    assert [p.batch_shape for p in both.parts] == [(2,), (1,)]
    x = 0.5 + 0.1 * torch.randn(3, 5, 3, generator=gen(2), dtype=D)
    f, g, h = both.mean_grad_hess(x)
    for i, part in enumerate((a, b, c)):
        fi, gi, hi = part.mean_grad_hess(x[i : i + 1])
        torch.testing.assert_close(f[i], fi[0])
        torch.testing.assert_close(g[i], gi[0])
        torch.testing.assert_close(h[i], hi[0])
    # Same classes batch into one parametric shape instead.
    assert isinstance(concat_shapes([a, a]), Sphere)
    shifted = OffsetPotential(a, 0.25)
    torch.testing.assert_close(shifted.mean(x[:1]), a.mean(x[:1]) - 0.25)


def test_voxel_rule_keeps_the_budget_and_spreads_the_points():
    ball = Sphere(torch.tensor([0.55, 0.0, 0.04], dtype=D), 0.04)
    p, _ = seen(ball, n=2000, noise=0.0)
    idx = voxel_subsample(p, 120)
    assert 60 < idx.numel() <= 120 and bool((idx[1:] > idx[:-1]).all())
    # Evenly spread: every seen point is within two voxel diagonals of a kept one.
    gap = torch.cdist(p, p[idx]).min(-1).values.max()
    assert float(gap) < 0.012
    assert voxel_subsample(p[:50], 120).tolist() == list(range(50))


def test_mirror_completion_puts_the_seen_side_on_the_unseen_one():
    from torch_gpis.sensing import stereo
    from torch_gpis.sim.camera import CameraConfig

    can = Cylinder(torch.tensor([[0.6, 0.1, 0.06]], dtype=D), 0.035, 0.06)
    p, n = seen(can, n=500, noise=0.0)
    obs = stereo(p, CameraConfig().stereo_camera(), with_normals=True)
    obs.normals = n
    back = mirror_completion(obs, can.center[0])
    # On the surface, facing away from the camera, normals still outward and unit.
    torch.testing.assert_close(can.signed_distance(back.points[None])[0],
                               torch.zeros(p.shape[0], dtype=D), atol=1e-12, rtol=0)  # fmt: skip
    side = back.normals[:, 2].abs() < 0.5  # the top cap faces the camera either way
    assert bool((((EYE - back.points) * back.normals).sum(-1)[side] < 0).all())
    _, g = can.mean_and_grad(back.points[None])
    cos = (g[0] / g[0].norm(dim=-1, keepdim=True) * back.normals).sum(-1)
    assert float(cos.median()) > 0.999  # (the potential's rims are rounded, hence the median)
    # Less trusted than the seen points.
    assert bool((torch.linalg.eigvalsh(back.point_cov)[:, 0] > torch.linalg.eigvalsh(
        obs.point_cov)[:, 0]).all())  # fmt: skip


def test_batched_estimates_equal_each_member_alone():
    from torch_gpis.sensing import stereo
    from torch_gpis.sim.camera import CameraConfig
    from torch_gpis.sim.camera_gp import CameraEstimate, batch_estimates

    cam = CameraConfig().stereo_camera()
    ests = []
    for k, (c, r, n) in enumerate((((0.55, 0.0, 0.04), 0.04, 300), ((0.6, 0.1, 0.03), 0.03, 150))):
        ball = Sphere(torch.tensor(c, dtype=D), r)
        p, nrm = seen(ball, n=n, noise=0.0, seed=k)
        obs = stereo(p, cam, with_normals=True)
        obs.normals = nrm
        slope = 20.0 + 10 * k
        ests.append(CameraEstimate(
            kwargs=obs.as_kwargs(normal_scale=slope), prior_points=p, length_scale=r,
            variance=1.0 - 0.2 * k, normal_scale=slope, center=ball.center.reshape(3),
            half_extent=torch.full((3,), r, dtype=D), top=c[2] + r, radius=r, n_points=len(p),
        ))  # fmt: skip
    both = batch_estimates(ests)
    x = torch.tensor([[[0.55, 0.0, 0.09], [0.6, 0.1, 0.03], [0.5, 0.05, 0.02]]], dtype=D)
    f2, g2 = both.mean_and_grad(x.expand(2, 3, 3))
    for b in range(2):
        f1, g1 = batch_estimates([ests[b]]).mean_and_grad(x)
        torch.testing.assert_close(f2[b], f1[0], atol=1e-9, rtol=1e-9)
        torch.testing.assert_close(g2[b], g1[0], atol=1e-8, rtol=1e-8)
    # Negative at each ball's centre, zero on its seen surface.
    assert float(both.mean(torch.stack([e.center for e in ests])[:, None])[0, 0]) < 0
