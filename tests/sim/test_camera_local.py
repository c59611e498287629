"""The camera GP's dense-or-local rule: past DENSE_ROWS the observations go through LocalGPIS."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("pybullet")

from tests.helpers import gen  # noqa: E402
from torch_gpis.gp.gpis import GPIS, Posterior  # noqa: E402
from torch_gpis.gp.local import LocalPosterior  # noqa: E402
from torch_gpis.shapes import Sphere  # noqa: E402

D = torch.float64


def estimate(center, radius, n, seed):
    """A camera estimate of a ball: stereo noise, true normals, the back seen too (as the
    mirror completion of a real estimate fills it)."""
    from torch_gpis.sensing import stereo
    from torch_gpis.sim.camera import CameraConfig
    from torch_gpis.sim.camera_gp import CameraEstimate

    ball = Sphere(torch.tensor(center, dtype=D), radius)
    p, nrm = ball.sample_surface(n, generator=gen(seed))
    p, nrm = p.reshape(-1, 3), nrm.reshape(-1, 3)
    keep = torch.ones(p.shape[0], dtype=torch.bool)
    obs = stereo(p[keep], CameraConfig().stereo_camera(), with_normals=True)
    obs.normals = nrm[keep]
    slope = 1.0 / radius
    return CameraEstimate(
        kwargs=obs.as_kwargs(normal_scale=slope), prior_points=p[keep], length_scale=radius,
        variance=1.0, normal_scale=slope, center=ball.center.reshape(3),
        half_extent=torch.full((3,), radius, dtype=D), top=center[2] + radius, radius=radius,
        n_points=int(keep.sum()),
    )  # fmt: skip


def test_more_rows_than_the_dense_limit_go_through_local_experts(monkeypatch):
    from torch_gpis.sim import camera_gp

    ests = [estimate((0.55, 0.0, 0.04), 0.04, 500, 0), estimate((0.6, 0.1, 0.05), 0.05, 400, 1)]
    rows = max(int(e.kwargs["mask"].sum()) * 4 for e in ests)  # every point has a normal
    assert camera_gp.batch_estimates(ests).__class__ is Posterior  # the default limit: dense
    monkeypatch.setattr(camera_gp, "DENSE_ROWS", rows - 1)
    local = camera_gp.batch_estimates(ests)
    assert isinstance(local, LocalPosterior) and local.batch_shape == (2,)
    assert local.num_cells > 2  # really split into cells (the length scale is the radius)
    # the dense posterior on the same observations, hyperparameters and prior mean
    dense = GPIS(local.model.kernel, prior_mean=local.model.prior_mean).condition(
        local.data.x, local.data.n, point_noise=local.data.pn, normal_noise=local.data.nn,
        mask=local.data.m, normal_mask=local.data.nm, values=local.data.y,
        normal_scale=local.data.scale,
    )  # fmt: skip
    # queries within half a radius (length scale) of each ball's surface
    u = torch.randn(2, 400, 3, generator=gen(5), dtype=D)
    u = u / u.norm(dim=-1, keepdim=True)
    t = torch.rand(2, 400, 1, generator=gen(6), dtype=D) + 0.5
    c = torch.stack([e.center for e in ests])[:, None]
    r = torch.tensor([0.04, 0.05], dtype=D)[:, None, None]
    xq = c + t * r * u
    f, g = local.mean_and_grad(xq)
    fd, gd = dense.mean_and_grad(xq)
    rel = (g - gd).norm(dim=-1) / gd.norm(dim=-1)

    assert float((f - fd).abs().max()) < 2e-3
    assert float(rel.quantile(0.99)) < 1e-2
    # inside negative, outside positive, as the dense one
    assert bool((local.mean(c) < 0).all())
    # the rows of a touch update go through the same experts
    p = (c + r * torch.tensor([0.0, 0.0, 1.0], dtype=D)).reshape(2, 1, 3)
    up = local.update(p, None, values=torch.zeros(2, 1, dtype=D))
    assert isinstance(up, LocalPosterior)
    torch.testing.assert_close(up.mean(p), torch.zeros(2, 1, dtype=D), atol=2e-3, rtol=0)
