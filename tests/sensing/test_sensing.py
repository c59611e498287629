import math

import pytest
import torch

from tests.helpers import gen
from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.sensing import (
    Observations,
    StereoCamera,
    fuse,
    input_noise_variance,
    laser,
    stack,
    stereo,
    tactile,
)
from torch_gpis.shapes import Sphere

F64 = torch.float64


def _camera(**kw):
    """Camera at 1 m on -x looking along +x (world x = camera z)."""
    eye = torch.tensor([-1.0, 0.0, 0.0], dtype=F64)
    return StereoCamera.look_at(eye, torch.zeros(3, dtype=F64), **kw)


def _quad(v, cov):
    return torch.einsum("...i,...ij,...j->...", v, cov, v)


def test_stereo_noise_geometry_along_and_across_the_ray():
    cam = _camera(focal_length=800.0, baseline=0.12, disparity_std=0.5, pixel_std=0.5)
    pts = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.3, -0.2]], dtype=F64)
    obs = stereo(pts, cam)
    cov = obs.point_cov
    ray = torch.nn.functional.normalize(pts - cam.position, dim=-1)
    z = cam.to_camera(pts)[..., 2]
    dist = (pts - cam.position).norm(dim=-1)
    # Along the ray: |P| Z sd / (f b); across it (for the on-axis points): Z sp / f.
    torch.testing.assert_close(_quad(ray, cov), (dist * z * 0.5 / (800 * 0.12)) ** 2)
    across = torch.tensor([0.0, 0.0, 1.0], dtype=F64).expand(2, 3)
    torch.testing.assert_close(_quad(across, cov[:2]), (z[:2] * 0.5 / 800) ** 2)
    # Numbers: 1 m away the depth std is 5.2 mm, the lateral one 0.63 mm (8x smaller).
    torch.testing.assert_close(_quad(ray[0], cov[0]).sqrt(), torch.tensor(1 / 192, dtype=F64))
    # Twice as far: 4x worse along the ray, 2x across.
    torch.testing.assert_close(
        _quad(ray[1], cov[1]) / _quad(ray[0], cov[0]), torch.tensor(16.0, dtype=F64)
    )
    # On the optical axis the ray is the principal axis; off axis the lateral (image-plane)
    # part tilts it slightly.
    ev, vec = torch.linalg.eigh(cov)
    cos = (vec[..., :, -1] * ray).sum(-1).abs()
    torch.testing.assert_close(cos[:2], torch.ones(2, dtype=F64))
    assert 1 - 1e-4 < float(cos[2]) < 1 - 1e-7
    assert bool((ev[..., -1] > 50 * ev[..., -2]).all())
    # Expected normals point back to the camera.
    torch.testing.assert_close(obs.normals, -ray)


def test_stereo_covariance_matches_monte_carlo_triangulation():
    cam = _camera(disparity_std=0.3, pixel_std=0.4)
    x = torch.tensor([[0.2, 0.1, -0.05]], dtype=F64)
    uv, disp = cam.project(x)
    torch.testing.assert_close(cam.triangulate(uv, disp), x)
    g = gen(0)
    n = 200_000
    uv_s = uv + 0.4 * torch.randn(n, 2, generator=g, dtype=F64)
    d_s = disp + 0.3 * torch.randn(n, generator=g, dtype=F64)
    xs = cam.triangulate(uv_s, d_s)
    emp = torch.cov(xs.T)
    torch.testing.assert_close(emp, cam.point_covariance(x)[0], rtol=0.03, atol=1e-9)


def test_laser_noise_geometry():
    o = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
    u = torch.tensor([[0.0, 0.0, -2.0], [0.6, 0.0, -0.8]], dtype=F64)  # not unit on purpose
    r = torch.tensor([0.9, 1.5], dtype=F64)
    obs = laser(o, u, r, range_std=1e-3, angular_std=2e-4)
    un = torch.nn.functional.normalize(u, dim=-1)
    torch.testing.assert_close(obs.points, o + r[:, None] * un)
    torch.testing.assert_close(_quad(un, obs.point_cov), torch.full((2,), 1e-6, dtype=F64))
    perp = torch.tensor([[0.0, 1.0, 0.0], [0.8, 0.0, 0.6]], dtype=F64)
    torch.testing.assert_close(_quad(perp, obs.point_cov), (r * 2e-4) ** 2)
    torch.testing.assert_close(obs.normals, -un)
    assert bool(obs.normal_mask.all())
    # 2-D works too.
    o2 = laser(
        torch.zeros(1, 2, dtype=F64),
        torch.tensor([[1.0, 0.0]], dtype=F64),
        torch.tensor([2.0], dtype=F64),
    )
    torch.testing.assert_close(o2.points, torch.tensor([[2.0, 0.0]], dtype=F64))


def test_tactile_is_precise_and_normalises():
    p = torch.tensor([[0.1, 0.0, 0.0], [0.0, 0.1, 0.0]], dtype=F64)
    n = torch.tensor([[2.0, 0.0, 0.0], [0.0, 0.5, 0.0]], dtype=F64)
    obs = tactile(p, n, point_std=1e-3, normal_std=0.05)
    torch.testing.assert_close(obs.normals, torch.nn.functional.normalize(n, dim=-1))
    torch.testing.assert_close(obs.point_cov, 1e-6 * torch.eye(3, dtype=F64).expand(2, 3, 3))
    torch.testing.assert_close(obs.normal_noise, 0.0025 * torch.eye(3, dtype=F64).expand(2, 3, 3))


def test_input_noise_variance_and_kwargs():
    cov = torch.tensor([[[4.0, 1.0], [1.0, 2.0]]], dtype=F64)
    g = torch.tensor([[1.0, -2.0]], dtype=F64)
    # 1 * 4 + 2 * (1 * 1 * -2) + 4 * 2 = 8
    torch.testing.assert_close(input_noise_variance(cov, g), torch.tensor([8.0], dtype=F64))
    with pytest.raises(ShapeError, match="point_cov"):
        input_noise_variance(cov, torch.ones(1, 3, dtype=F64))
    # A stereo point facing the camera gets the depth variance (x normal_scale^2) as value
    # noise; a laser point at the same place gets far less.
    cam = _camera()
    x = torch.zeros(1, 3, dtype=F64)
    st = stereo(x, cam)
    las = laser(cam.position.unsqueeze(0), x - cam.position, torch.ones(1, dtype=F64))
    kst, kla = st.as_kwargs(normal_scale=2.0), las.as_kwargs(normal_scale=2.0)
    depth_var = (1 / 192) ** 2
    torch.testing.assert_close(kst["point_noise"], torch.tensor([1e-6 + 4 * depth_var], dtype=F64))
    torch.testing.assert_close(kla["point_noise"], torch.tensor([1e-6 + 4 * 0.5e-3**2], dtype=F64))
    assert kst["normals"] is None and kla["normals"] is not None
    torch.testing.assert_close(kla["normal_noise"], 4 * 0.09 * torch.eye(3, dtype=F64)[None])
    # A surface seen edge-on (normal across the ray) only feels the lateral noise.
    sphere = Sphere(torch.tensor([0.0, 0.0, -0.05], dtype=F64), 0.05)
    k_pot = st.as_kwargs(potential=sphere)
    _, grad = sphere.mean_and_grad(x)
    lateral = (1.0 * 0.5 / 800) ** 2
    torch.testing.assert_close(k_pot["point_noise"], 1e-6 + grad.norm(dim=-1) ** 2 * lateral)


def test_fuse_broadcasts_concatenates_and_compacts():
    cam = _camera()
    pts = torch.randn(2, 4, 3, generator=gen(1), dtype=F64) * 0.05
    st = stereo(pts, cam, with_normals=False)  # batch (2,)
    contacts = tactile(
        torch.tensor([[0.05, 0, 0]], dtype=F64), torch.tensor([[1.0, 0, 0]], dtype=F64)
    )  # unbatched: shared by both
    fused = fuse(st, contacts)
    assert fused.points.shape == (2, 5, 3) and fused.batch_shape == (2,)
    torch.testing.assert_close(fused.points[:, :4], pts)
    torch.testing.assert_close(fused.point_cov[1, 4], 1e-6 * torch.eye(3, dtype=F64))
    assert fused.normal_mask.tolist() == [[False] * 4 + [True]] * 2
    # Compact: real entries first, all-padding columns gone.
    mask = torch.tensor([[True, False, True, False], [False, False, True, False]])
    sparse = stereo(pts, cam, mask=mask)
    c = fuse(sparse, compact=True)
    assert c.points.shape == (2, 2, 3)
    assert c.mask.tolist() == [[True, True], [True, False]]
    torch.testing.assert_close(c.points[0], pts[0, [0, 2]])
    torch.testing.assert_close(c.points[1, 0], pts[1, 2])


def test_stack_pads_with_masks():
    a = tactile(torch.ones(3, 2, dtype=F64), torch.ones(3, 2, dtype=F64))
    b = tactile(torch.zeros(1, 2, dtype=F64), torch.ones(1, 2, dtype=F64))
    s = stack([a, b])
    assert s.points.shape == (2, 3, 2)
    assert s.mask.tolist() == [[True] * 3, [True, False, False]]
    torch.testing.assert_close(s.normals[1, 1:].norm(dim=-1), torch.ones(2, dtype=F64))


def test_bad_input():
    cam = _camera()
    nan = float("nan")
    with pytest.raises(InputDataError, match="points"):
        stereo(torch.tensor([[nan, 0.0, 0.0]], dtype=F64), cam)
    with pytest.raises(InputDataError, match="behind"):
        stereo(torch.tensor([[-2.0, 0.0, 0.0]], dtype=F64), cam)
    with pytest.raises(ShapeError, match="points"):
        stereo(torch.zeros(2, 2, dtype=F64), cam)
    # Masked NaN readings are documented as ignored.
    obs = stereo(
        torch.tensor([[nan, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=F64),
        cam,
        mask=torch.tensor([False, True]),
    )
    assert bool(torch.isfinite(obs.as_kwargs()["point_noise"]).all())
    assert bool(torch.isfinite(obs.points).all())
    with pytest.raises(InputDataError, match="directions"):
        laser(torch.zeros(1, 3, dtype=F64), torch.zeros(1, 3, dtype=F64), torch.ones(1, dtype=F64))
    with pytest.raises(InputDataError, match="ranges"):
        laser(torch.zeros(1, 3, dtype=F64), torch.ones(1, 3, dtype=F64), -torch.ones(1, dtype=F64))
    with pytest.raises(InputDataError, match="ranges"):
        laser(
            torch.zeros(1, 3, dtype=F64),
            torch.ones(1, 3, dtype=F64),
            torch.tensor([nan], dtype=F64),
        )
    with pytest.raises(InputDataError, match="normals"):
        tactile(torch.zeros(1, 3, dtype=F64), torch.zeros(1, 3, dtype=F64))
    with pytest.raises(InputDataError, match="rotation"):
        StereoCamera(torch.zeros(3, dtype=F64), 2 * torch.eye(3, dtype=F64))
    with pytest.raises(ShapeError, match="normal_noise"):
        Observations(**{**vars(obs), "normal_noise": torch.zeros(3, dtype=F64)})
    with pytest.raises(InputDataError, match="normal_std"):
        tactile(torch.zeros(1, 3, dtype=F64), torch.ones(1, 3, dtype=F64), normal_std=-1.0)


# ------------------------------------------------------------------------------------------------
# against the GP


def _gp(ls=0.05):
    from torch_gpis import GPIS, SquaredExponential

    return GPIS(SquaredExponential(length_scale=ls, variance=1.0), prior_mean=1.0)


def _sphere_views(dtype=F64):
    """Stereo and laser readings of the camera-facing cap of a 5 cm ball 1 m away."""
    sphere = Sphere(torch.zeros(3, dtype=dtype), 0.05)
    p, n = sphere.sample_surface(400, generator=gen(2))
    cam = StereoCamera.look_at(torch.tensor([-1.0, 0, 0], dtype=dtype), torch.zeros(3, dtype=dtype))
    front = (n[:, 0] < -0.5).nonzero().flatten()[:12]
    p_vis = p[front]
    st = stereo(p_vis, cam, with_normals=True)
    # A long-range scanner (5 mm range noise) so that neither sensor dominates.
    las = laser(
        cam.position.expand(len(front), 3),
        p_vis - cam.position,
        (p_vis - cam.position).norm(dim=-1),
        range_std=5e-3,
    )
    return sphere, p_vis, st, las


def test_stereo_point_counts_for_less_than_laser_along_its_ray():
    gp = _gp()
    cam = _camera()
    x = torch.zeros(1, 3, dtype=F64)
    st = stereo(x, cam, with_normals=False)
    las = laser(cam.position[None], x - cam.position, torch.ones(1, dtype=F64), with_normals=False)
    v_st = gp.condition(**st.as_kwargs()).variance(x)
    v_la = gp.condition(**las.as_kwargs()).variance(x)
    # One observation: posterior variance s2 n / (s2 + n) with n the total value noise.
    n_st, n_la = 1e-6 + (1 / 192) ** 2, 1e-6 + 0.5e-3**2
    torch.testing.assert_close(v_st, torch.tensor([n_st / (1 + n_st)], dtype=F64))
    torch.testing.assert_close(v_la, torch.tensor([n_la / (1 + n_la)], dtype=F64))
    assert float(v_st) > 20 * float(v_la)
    # With the potential's expected gradient across the ray, the stereo point is precise again.
    # (decay 1 m: slope ~1 on the surface, the same as normal_scale = 1.)
    side = Sphere(torch.tensor([0.0, 0.0, -0.05], dtype=F64), 0.05, decay=1.0)
    v_side = gp.condition(**st.as_kwargs(potential=side)).variance(x)
    assert float(v_side) < float(v_st) / 10


def test_fusion_lowers_posterior_variance_and_equals_update():
    sphere, p_vis, st, las = _sphere_views()
    gp = _gp()
    q = p_vis + 0.003 * torch.randn(p_vis.shape, generator=gen(3), dtype=F64)
    fused = fuse(st, las)
    post_f = gp.condition(**fused.as_kwargs())
    v_f = post_f.variance(q)
    v_s = gp.condition(**st.as_kwargs()).variance(q)
    v_l = gp.condition(**las.as_kwargs()).variance(q)
    assert bool((v_f < v_s).all()) and bool((v_f < v_l).all())
    assert bool((v_f < 0.9 * torch.minimum(v_s, v_l)).any())
    # One fused call equals condition + update.
    post_u = gp.condition(**st.as_kwargs()).update(**las.as_kwargs())
    torch.testing.assert_close(post_u.mean(q), post_f.mean(q))
    torch.testing.assert_close(post_u.variance(q), v_f)
    # And the estimate sits on the ball's surface where observed.
    torch.testing.assert_close(
        post_f.mean(p_vis), torch.zeros(len(p_vis), dtype=F64), atol=0.02, rtol=0
    )


def test_stacked_batch_equals_loop_through_gp():
    gp = _gp(0.1)
    a = tactile(
        torch.tensor([[0.05, 0.0], [0.0, 0.05], [-0.05, 0.0]], dtype=F64),
        torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]], dtype=F64),
    )
    b = tactile(torch.tensor([[0.0, -0.04]], dtype=F64), torch.tensor([[0.0, -1.0]], dtype=F64))
    s = stack([a, b])
    q = torch.randn(5, 2, generator=gen(4), dtype=F64) * 0.05
    post = gp.condition(**s.as_kwargs())
    f, v = post.mean(q), post.variance(q)
    for i, o in enumerate((a, b)):
        p1 = gp.condition(**o.as_kwargs())
        torch.testing.assert_close(f[i], p1.mean(q))
        torch.testing.assert_close(v[i], p1.variance(q))
    assert math.isfinite(float(v.sum()))


def test_batched_camera_equals_loop_and_float32():
    eyes = torch.tensor([[-1.0, 0.0, 0.0], [0.0, -1.5, 0.3]], dtype=F64)
    cams = StereoCamera.look_at(eyes, torch.zeros(2, 3, dtype=F64))
    pts = torch.randn(2, 6, 3, generator=gen(5), dtype=F64) * 0.05
    obs = stereo(pts, cams, with_normals=True)
    for b in range(2):
        one = stereo(pts[b], StereoCamera.look_at(eyes[b], torch.zeros(3, dtype=F64)), True)
        torch.testing.assert_close(obs.point_cov[b], one.point_cov)
        torch.testing.assert_close(
            obs.as_kwargs()["point_noise"][b], one.as_kwargs()["point_noise"]
        )
    cams32 = StereoCamera.look_at(eyes.float(), torch.zeros(2, 3))
    obs32 = stereo(pts.float(), cams32, with_normals=True)
    assert obs32.point_cov.dtype == torch.float32
    torch.testing.assert_close(obs32.point_cov.double(), obs.point_cov, rtol=1e-4, atol=1e-12)
    las32 = laser(torch.zeros(1, 3), torch.ones(4, 3), torch.ones(4))
    assert las32.as_kwargs()["point_noise"].dtype == torch.float32
