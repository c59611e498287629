"""Every batched path on another device and dtype: outputs follow the inputs, values match CPU.

Each test runs a path on CPU in float64 (the reference) and again on a target: CPU in float32
(runs everywhere: the dtype follows) and CUDA in float64 and float32 (marked ``cuda``, skipped
without a GPU). The outputs must be on the target's device with its dtype and equal the
reference within the dtype's tolerance.
"""

from __future__ import annotations

import math

import pytest
import torch

from tests.helpers import gen
from torch_gpis import GPIS, Box, Cylinder, LocalGPIS, Sphere, SquaredExponential
from torch_gpis.sensing import fuse, laser, stereo, tactile
from torch_gpis.sensing.stereo import StereoCamera

D = torch.float64
_CUDA = [pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")]
TARGETS = [
    pytest.param(("cpu", torch.float32), id="cpu-float32"),
    pytest.param(("cuda", torch.float64), id="cuda-float64", marks=_CUDA),
    pytest.param(("cuda", torch.float32), id="cuda-float32", marks=_CUDA),
]
# float32 against the float64 reference: the GP's conditioning amplifies rounding
TOL = {torch.float64: {"atol": 1e-7, "rtol": 1e-6}, torch.float32: {"atol": 2e-3, "rtol": 2e-3}}


def like(t, target):
    """``t`` (a float64 CPU tensor) on the target device and dtype."""
    device, dtype = target
    return t.to(device=device, dtype=dtype if t.is_floating_point() else t.dtype)


def check(out, ref, target, tol=None):
    """``out`` lies on the target and matches the CPU float64 ``ref`` (tensors or sequences)."""
    if torch.is_tensor(out):
        out, ref = [out], [ref]
    device, dtype = target
    for o, r in zip(out, ref, strict=True):
        assert o.device.type == device, f"output on {o.device}, expected {device}"
        if r.is_floating_point():
            assert o.dtype == dtype, f"output dtype {o.dtype}, expected {dtype}"
            torch.testing.assert_close(o.cpu().double(), r, **(tol or TOL[dtype]))
        else:
            assert torch.equal(o.cpu(), r)


def sphere_data(B=2, N=60, seed=0):
    n = torch.randn(B, N, 3, generator=gen(seed), dtype=D)
    n = n / n.norm(dim=-1, keepdim=True)
    return 0.8 * n, n


@pytest.mark.parametrize("target", TARGETS)
def test_gp_condition_predict_update(target):
    x, n = sphere_data()
    mask = torch.ones(2, 60, dtype=torch.bool)
    mask[1, 50:] = False
    xq = 2 * torch.rand(2, 30, 3, generator=gen(1), dtype=D) - 1
    gp = GPIS(SquaredExponential(0.6, 1.0))

    def run(t):
        post = gp.condition(t(x), t(n), mask=t(mask))
        up = post.update(t(x[:, :3] * 1.2), t(n[:, :3]))
        return [*post.mean_grad_hess(t(xq)), post.variance(t(xq)), up.mean(t(xq))]

    # float32 Cholesky of a 240-row Gram with noise 1e-4: looser
    tol = {"atol": 2e-2, "rtol": 2e-2} if target[1] == torch.float32 else None
    check(run(lambda a: like(a, target)), run(lambda a: a), target, tol)


@pytest.mark.parametrize("target", TARGETS)
def test_local_gpis_cells_coarse_level_update(target):
    x, n = sphere_data(N=300, seed=2)
    x = 3.0 * x  # radius 2.4: several cells of side 3 l = 1.2
    xq = 2.4 * (1 + 0.3 * torch.rand(2, 40, 1, generator=gen(3), dtype=D)) * n[:, :40]
    model = LocalGPIS(SquaredExponential(0.4, 1.0))

    def run(t):
        post = model.condition(t(x), t(n), point_noise=1e-3, normal_noise=1e-2)
        assert post.num_cells > 4
        up = post.update(t(x[:, :5]), t(n[:, :5]), point_noise=1e-3, normal_noise=1e-2)
        return [*post.mean_grad_hess(t(xq)), post.variance(t(xq)), up.mean(t(xq))]

    tol = {"atol": 2e-2, "rtol": 2e-2} if target[1] == torch.float32 else None
    check(run(lambda a: like(a, target)), run(lambda a: a), target, tol)


@pytest.mark.parametrize("target", TARGETS)
def test_fit_shape(target):
    from torch_gpis import fit_shape

    x, n = sphere_data(B=1, N=80, seed=4)
    x, n = x[0] + torch.tensor([0.1, 0.0, 0.0], dtype=D), n[0]
    xq = torch.tensor([[0.1, 0.0, 0.0], [1.0, 0.0, 0.0], [0.1, 0.5, 0.5]], dtype=D)
    ref = fit_shape(x, n).mean_and_grad(xq)
    out = fit_shape(like(x, target), like(n, target)).mean_and_grad(like(xq, target))
    # the hyperparameters come from an optimiser: its float32 path ends elsewhere
    tol = (
        {"atol": 5e-2, "rtol": 5e-2} if target[1] == torch.float32 else {"atol": 1e-5, "rtol": 1e-4}
    )
    check(out, ref, target, tol)


@pytest.mark.parametrize("target", TARGETS)
def test_sensors_and_fusion(target):
    p = torch.randn(20, 3, generator=gen(5), dtype=D) * 0.05 + torch.tensor([0.5, 0.0, 0.05])
    nrm = torch.randn(20, 3, generator=gen(6), dtype=D)
    nrm = nrm / nrm.norm(dim=-1, keepdim=True)
    origin = torch.tensor([[1.0, 0.3, 0.5]], dtype=D)

    def run(t):
        cam = StereoCamera.look_at(t(torch.tensor([1.2, 0.5, 0.6], dtype=D)),
                                   t(torch.tensor([0.5, 0.0, 0.05], dtype=D)))  # fmt: skip
        s = stereo(t(p), cam, with_normals=True)
        u = t(p) - t(origin)
        las = laser(t(origin), u, u.norm(dim=-1))
        tac = tactile(t(p[:4]), t(nrm[:4]))
        f = fuse(s, las, tac)
        kw = f.as_kwargs(normal_scale=10.0)
        return [kw[k] for k in ("points", "normals", "point_noise", "normal_noise", "mask")]

    check(run(lambda a: like(a, target)), run(lambda a: a), target)


@pytest.mark.parametrize("target", TARGETS)
def test_shapes(target):
    c = torch.tensor([[0.1, 0.0, 0.0], [0.0, 0.2, 0.1]], dtype=D)
    xq = torch.rand(2, 25, 3, generator=gen(7), dtype=D) - 0.5

    def run(t):
        out = []
        for s in (
            Sphere(t(c), t(torch.tensor([0.2, 0.3], dtype=D))),
            Box(
                t(c),
                t(torch.tensor([[0.1, 0.2, 0.15]], dtype=D)).expand(2, 3),
                yaw=t(torch.tensor([0.3, -0.2], dtype=D)),
            ),  # fmt: skip
            Cylinder(t(c), t(torch.tensor([0.1, 0.2], dtype=D)), t(torch.tensor(0.15, dtype=D))),
        ):
            out += list(s.mean_grad_hess(t(xq)))
        return out

    check(run(lambda a: like(a, target)), run(lambda a: a), target)


@pytest.mark.parametrize("target", TARGETS)
def test_combinators_and_parametric_fits(target):
    from torch_gpis.shapes import concat_shapes, inflate
    from torch_gpis.sim.perception import fit_parametric

    a = Sphere(torch.tensor([[0.5, 0.0, 0.04]], dtype=D), torch.tensor([0.04], dtype=D))
    b = Box(torch.tensor([[0.6, 0.1, 0.05]], dtype=D), torch.tensor([[0.03, 0.02, 0.05]], dtype=D),
            yaw=torch.tensor([0.2], dtype=D))  # fmt: skip
    c = Cylinder(torch.tensor([[0.45, -0.1, 0.05]], dtype=D), torch.tensor([0.03], dtype=D),
                 torch.tensor([0.05], dtype=D))  # fmt: skip
    x = 0.5 + 0.1 * torch.randn(3, 5, 3, generator=gen(12), dtype=D)

    def run(device, dtype):
        def t(v):
            return v.to(device=device, dtype=dtype)

        moved = [s.to(device=device, dtype=dtype) for s in (a, b, c)]
        both = concat_shapes([moved[0], moved[1], moved[0]])  # interleaved: a ConcatPotential
        assert all(r.device == moved[0].device for r in both.rows)  # no copy per call
        out = list(both.mean_grad_hess(t(x)))
        out += list(inflate(moved[1], 0.01).mean_grad_hess(t(x[:1])))
        for kind, shape in (("box", b), ("cylinder", c), ("ball", a)):
            p, n = shape.sample_surface(400, generator=gen(13))
            out.append(fit_parametric(kind, t(p[0]), t(n[0]), table_height=0.0).center)
        return out

    tol = {"atol": 1e-3, "rtol": 1e-3} if target[1] == torch.float32 else None
    check(run(*target), run("cpu", D), target, tol)


@pytest.fixture(scope="module")
def robot():
    pytest.importorskip("pytorch_kinematics")
    from torch_gpis import Robot

    return Robot()


@pytest.mark.parametrize("target", TARGETS)
def test_robot_kinematics_and_controller_step(robot, target):
    from torch_gpis import ReachGraspController

    q = robot.home(3) + 0.2 * (torch.rand(3, robot.n_joints, generator=gen(8), dtype=D) - 0.5)
    kin = robot.forward(q, jacobian=False)
    center = kin.pos[:, 0] - 0.1 * kin.z[:, 0]
    ctl = ReachGraspController(robot)

    def run(t):
        k = robot.forward(t(q))
        res = ctl.step(Sphere(t(center), 0.04), t(q))
        return [k.pos, k.z, k.jac_pos, k.jac_z, res.q, res.dq]

    tol = {"atol": 1e-3, "rtol": 1e-3} if target[1] == torch.float32 else None
    check(run(lambda a: like(a, target)), run(lambda a: a), target, tol)


@pytest.mark.parametrize("target", TARGETS)
def test_robot_constant_buffers_stay_on_the_target(robot, target, monkeypatch):
    lo, hi = robot.limits()
    u = torch.rand(4, robot.n_joints, generator=gen(11), dtype=D)
    q = lo + 0.02 + u * (hi - lo - 0.04)

    def run(t):
        k = robot.forward(t(q))
        ka = robot.forward(t(q).clone().requires_grad_(True), autograd=True)
        return [k.pos, k.jac_pos, k.jac_z, ka.pos.detach(), *robot.limits(t(q)),
                robot.radii(t(q)), robot.home(2, like=t(q)), robot.skeleton(t(q))]  # fmt: skip

    ref = run(lambda a: a)
    first = run(lambda a: like(a, target))  # builds the target's buffers
    b = robot.buffers(like(q, target))
    for t in (b.lower, b.coupling, b.point_frame, b.jac_points, b.jac_cd, b.segments):
        assert t.device.type == target[0]
    base = {id(t) for t in (robot._lower, robot._upper, robot._coupling, robot._offset,
                            robot.radius, robot._home, robot._point_frame, robot._point_offset,
                            robot._jac_points, robot._jac_cd, robot._segments)}  # fmt: skip
    copies = []
    to = torch.Tensor.to

    def spy(self, *args, **kwargs):
        copies.extend([self.shape] if id(self) in base else [])
        return to(self, *args, **kwargs)

    monkeypatch.setattr(torch.Tensor, "to", spy)
    second = run(lambda a: like(a, target))
    assert copies == [] and robot.buffers(like(q, target)) is b
    for x, y in zip(first, second, strict=True):
        assert torch.equal(x, y)
    tol = {"atol": 1e-3, "rtol": 1e-3} if target[1] == torch.float32 else None
    check(second, ref, target, tol)


@pytest.mark.parametrize("target", TARGETS)
def test_metrics(target):
    from torch_gpis.geometry.metrics import chamfer_distance, iou, similarity

    a = torch.rand(2, 50, 3, generator=gen(9), dtype=D)
    b = torch.rand(2, 40, 3, generator=gen(10), dtype=D)
    c = torch.zeros(2, 3, dtype=D)
    r1, r2 = torch.tensor([0.5, 0.6], dtype=D), torch.tensor([0.55, 0.5], dtype=D)

    def run(t):
        e, g = Sphere(t(c), t(r1)), Sphere(t(c), t(r2))
        return [iou(e, g, -1.0, 1.0, 24, dim=3), similarity(e, g, -1.0, 1.0, 24, dim=3),
                chamfer_distance(t(a), t(b))]  # fmt: skip

    # grid metrics count cells: exact unless a cell centre sits on the surface within rounding
    check(run(lambda a: like(a, target)), run(lambda a: a), target, {"atol": 1e-3, "rtol": 0})


@pytest.mark.parametrize("target", TARGETS)
def test_meshes(target):
    from torch_gpis.geometry.mesh import (
        marching_cubes,
        project_to_surface,
        sample_potential_surface,
    )

    c = torch.tensor([0.05, 0.0, -0.02], dtype=D)
    x0 = torch.randn(30, 3, generator=gen(11), dtype=D) * 0.1 + c

    def run(t):
        s = Sphere(t(c), 0.3)
        mesh = marching_cubes(s, -0.5, 0.5, 20)
        p = project_to_surface(s, t(x0))
        g = torch.Generator(device=target[0] if t(c).device.type != "cpu" else "cpu")
        sp, sn = sample_potential_surface(s, 50, -0.5, 0.5, 16, generator=g.manual_seed(0))
        on = s.mean(sp)  # sampled points lie on the surface with unit normals
        return [torch.as_tensor(mesh.vertices).to(t(c)), p, on, sn.norm(dim=-1)], sp

    out, sp = run(lambda a: like(a, target))
    ref, _ = run(lambda a: a)
    assert sp.device.type == target[0] and sp.dtype == target[1]
    check(out[:2], ref[:2], target, {"atol": 1e-4, "rtol": 0})
    zero = torch.zeros_like(ref[2])
    check(out[2:], [zero, torch.ones_like(zero)], target, {"atol": 1e-4, "rtol": 0})
    assert math.isclose(float(out[0][:, 0].mean()), 0.05, abs_tol=0.02)
