"""Tests of torch_gpis.control: task-variable Jacobians, the batched solve, diagnostics."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from tests.helpers import gen
from torch_gpis.control import ControllerConfig, ReachGraspController, default_tasks
from torch_gpis.control.robot import TIPS, Robot
from torch_gpis.control.rollout import rollout
from torch_gpis.control.tasks import Field
from torch_gpis.errors import DeviceDtypeError, InputDataError, ShapeError
from torch_gpis.gp.gpis import GPIS
from torch_gpis.gp.kernels import SquaredExponential
from torch_gpis.potential import Potential
from torch_gpis.shapes import Box, Sphere

B = 6


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


def configurations(robot: Robot, seed: int) -> torch.Tensor:
    """Random postures around home, with two joints pushed into the joint-limit margin."""
    lo, hi = robot.limits()
    q = robot.home(B) + 0.3 * (torch.rand(B, robot.n_joints, generator=gen(seed)) - 0.5).double()
    q[:, robot.joint_index("arm_1_joint")] = hi[0] - 0.04
    q[:, robot.joint_index("knuckle_joint")] = lo[7] + 0.03
    return torch.maximum(torch.minimum(q, hi - 1e-3), lo + 1e-3)


def objects_near_hand(robot: Robot, q: torch.Tensor, distance: float):
    """Spheres and boxes placed along the palm normal, ``distance`` below the palm."""
    kin = robot.forward(q, jacobian=False)
    palm, z = kin.pos[:, 0], kin.z[:, 0]
    centre = palm + (distance + 0.04) * z
    yaw = torch.linspace(0.0, 1.0, B, dtype=torch.float64)
    half = torch.tensor([0.035, 0.03, 0.04], dtype=torch.float64).expand(B, 3)
    return {"sphere": Sphere(centre, 0.04), "box": Box(centre, half, yaw=yaw)}


def gp_near_hand(robot: Robot, q: torch.Tensor):
    sphere = objects_near_hand(robot, q, 0.03)["sphere"]
    pts, nrm = sphere.sample_surface(40, generator=gen(5))
    gp = GPIS(SquaredExponential(length_scale=0.04, variance=1.0), prior_mean=1.0)
    return gp.condition(pts, normals=nrm, point_noise=1e-4, normal_noise=0.9, normal_scale=3.0)


def task_values(ctl: ReachGraspController, potential, q, approach):
    ctx = ctl.context(potential, q, approach)
    return {k: e.value for k, e in ctl.evaluate(ctx).items()}


def check_task_jacobians(ctl, potential, q, approach, eps, atol, rtol):
    ctx = ctl.context(potential, q, approach)
    evals = ctl.evaluate(ctx)
    active = {k for k, e in evals.items() if float(e.jac.abs().max()) > 0}
    # Every variable must be exercised by these configurations, or the test proves nothing.
    assert active == set(evals), set(evals) - active
    for j in range(q.shape[1]):
        dq = torch.zeros_like(q)
        dq[:, j] = eps
        plus = task_values(ctl, potential, q + dq, approach)
        minus = task_values(ctl, potential, q - dq, approach)
        for name, e in evals.items():
            fd = (plus[name] - minus[name]) / (2 * eps)
            torch.testing.assert_close(
                e.jac[..., j], fd, atol=atol, rtol=rtol, msg=lambda m, n=name, j=j: f"{n} q{j}: {m}"
            )


@pytest.mark.parametrize("shape", ["sphere", "box"])
@pytest.mark.parametrize("distance", [0.02, 0.15])
def test_task_jacobians_parametric(robot, shape, distance):
    q = configurations(robot, seed=1)
    pot = objects_near_hand(robot, q, distance)[shape]
    kin = robot.forward(q, jacobian=False)
    # Put the table just under the lowest hand probe so that the table variable is active.
    cfg = ControllerConfig(table_height=float(kin.pos[..., 2].min()) - 0.01)
    ctl = ReachGraspController(robot, cfg)
    # The approach point sits off the object so that the far-field blend is exercised.
    approach = pot.center + torch.tensor([0.02, -0.01, 0.0], dtype=torch.float64)
    check_task_jacobians(ctl, pot, q, approach, eps=1e-6, atol=2e-6, rtol=1e-5)


def test_task_jacobians_gp(robot):
    q = configurations(robot, seed=2)
    post = gp_near_hand(robot, q)
    kin = robot.forward(q, jacobian=False)
    ctl = ReachGraspController(robot, ControllerConfig(table_height=float(kin.pos[..., 2].min())))
    check_task_jacobians(ctl, post, q, None, eps=1e-6, atol=2e-6, rtol=1e-5)


def test_field_derivatives_against_autograd():
    # n = g / sigma and f / sigma: their analytic derivatives against autograd on a sphere.
    x = (0.1 * torch.randn(1, 7, 3, generator=gen(3), dtype=torch.float64)).requires_grad_(True)
    sphere = Sphere(torch.zeros(1, 3, dtype=torch.float64), 0.05)
    f, g, h = sphere.mean_grad_hess(x)
    fld = Field.from_potential(f, g, h, grad_floor=1e-3)
    for a in range(3):
        (dn,) = torch.autograd.grad(fld.n[..., a].sum(), x, retain_graph=True)
        torch.testing.assert_close(fld.dn[..., a, :], dn)
    (dd,) = torch.autograd.grad(fld.dist.sum(), x)
    torch.testing.assert_close(fld.ddist, dd)


def reference_step(ctl, potential, q, velocity):
    """Per-robot dense least squares on the stacked, square-root-weighted system."""
    cfg = ctl.config
    evals = ctl.evaluate(ctl.context(potential, q, None))
    out = []
    for b in range(q.shape[0]):
        rows, rhs = [], []
        for e in evals.values():
            w = e.precision[b].sqrt()
            rows.append(w[:, None] * e.jac[b])
            rhs.append(w * (e.target[b] - e.value[b]))
        hq = torch.full((q.shape[1],), cfg.H, dtype=q.dtype)
        dq_ = torch.full((q.shape[1],), cfg.damping, dtype=q.dtype)
        rows += [torch.diag(hq.sqrt()), torch.diag(dq_.sqrt())]
        rhs += [hq.sqrt() * (velocity[b] if cfg.dynamic else 0.0), torch.zeros_like(hq)]
        a, y = torch.cat(rows), torch.cat(rhs)
        out.append(torch.linalg.lstsq(a, y[:, None]).solution[:, 0])
    return torch.stack(out)


@pytest.mark.parametrize("dynamic", [True, False])
def test_step_solves_the_least_squares_problem(robot, dynamic):
    q = configurations(robot, seed=4)
    pot = objects_near_hand(robot, q, 0.05)["sphere"]
    cfg = ControllerConfig(max_step=1e3, dynamic=dynamic)  # no step clipping
    ctl = ReachGraspController(robot, cfg)
    velocity = 0.01 * torch.randn(q.shape, generator=gen(6), dtype=torch.float64)
    evals = ctl.evaluate(ctl.context(pot, q, None))
    dq = ctl.solve(evals, q, velocity)
    torch.testing.assert_close(dq, reference_step(ctl, pot, q, velocity), atol=1e-9, rtol=1e-7)
    if not dynamic:
        # The kinematic form is the dynamic one at zero velocity.
        dyn = ReachGraspController(robot, dataclasses.replace(cfg, dynamic=True))
        torch.testing.assert_close(dq, dyn.solve(evals, q, torch.zeros_like(q)))


def test_step_clips_and_respects_limits(robot):
    q = configurations(robot, seed=7)
    pot = objects_near_hand(robot, q, 0.2)["sphere"]
    ctl = ReachGraspController(robot, ControllerConfig(max_step=0.01))
    res = ctl.step(pot, q)
    assert float(res.dq.abs().max()) <= 0.01 + 1e-12
    lo, hi = robot.limits()
    assert bool(((res.q >= lo) & (res.q <= hi)).all())


def test_batched_step_equals_loop_and_diagnostics(robot):
    q = configurations(robot, seed=8)
    pot = objects_near_hand(robot, q, 0.03)["box"]
    ctl = ReachGraspController(robot)
    v = 0.01 * torch.randn(q.shape, generator=gen(9), dtype=torch.float64)
    res = ctl.step(pot, q, v)
    for b in range(B):
        single = Box(pot.center[b : b + 1], pot.half_extents[b : b + 1], yaw=pot.yaw[b : b + 1])
        rb = ctl.step(single, q[b : b + 1], v[b : b + 1])
        torch.testing.assert_close(rb.q, res.q[b : b + 1], atol=1e-12, rtol=1e-10)
        for k in res.costs:
            torch.testing.assert_close(rb.costs[k], res.costs[k][b : b + 1], atol=1e-12, rtol=1e-9)
    # Diagnostics are the weighted squared residuals of the evaluated variables.
    evals = ctl.evaluate(ctl.context(pot, q, None))
    for k, e in evals.items():
        torch.testing.assert_close(res.costs[k], (e.precision * (e.target - e.value) ** 2).sum(-1))
        torch.testing.assert_close(res.errors[k], (e.target - e.value).norm(dim=-1))
    tips = pot.mean_and_grad(robot.forward(q, jacobian=False).pos[:, robot.index(*TIPS)])
    est = tips[0] / torch.sqrt((tips[1] ** 2).sum(-1) + 1e-6)
    torch.testing.assert_close(res.tip_distance, est)


class Wrapped(Potential):
    """A potential that offers nothing but the abstract interface."""

    def __init__(self, inner: Potential) -> None:
        self.inner = inner

    dim = property(lambda self: self.inner.dim)
    batch_shape = property(lambda self: self.inner.batch_shape)
    dtype = property(lambda self: self.inner.dtype)
    device = property(lambda self: self.inner.device)

    def mean_grad_hess(self, x):
        return self.inner.mean_grad_hess(x)


def test_controller_sees_only_the_interface_and_float32(robot):
    q = configurations(robot, seed=10)
    pot = objects_near_hand(robot, q, 0.05)["sphere"]
    ctl = ReachGraspController(robot)
    torch.testing.assert_close(ctl.step(Wrapped(pot), q).q, ctl.step(pot, q).q)
    pot32 = Sphere(pot.center.float(), 0.04)
    r32 = ctl.step(pot32, q.float())
    assert r32.q.dtype == torch.float32
    torch.testing.assert_close(r32.q.double(), ctl.step(pot, q).q, atol=2e-4, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_posture_target_is_converted_once(robot, dtype, monkeypatch):
    from torch_gpis.control.tasks import HandPosture

    q = configurations(robot, seed=11).to(dtype)
    pot = objects_near_hand(robot, q.double(), 0.05)["sphere"]
    pot = Sphere(pot.center.to(dtype), 0.04)
    ctl = ReachGraspController(robot, tasks=None)
    task = ctl.tasks[[t.name for t in ctl.tasks].index("posture")]
    assert isinstance(task, HandPosture)
    seen = []
    to = torch.Tensor.to

    def spy(self, *args, **kwargs):
        seen.extend([self.shape] if self is task.open_q else [])
        return to(self, *args, **kwargs)

    monkeypatch.setattr(torch.Tensor, "to", spy)
    first = ctl.evaluate(ctl.context(pot, q))["posture"]
    assert len(seen) == 1
    second = ctl.evaluate(ctl.context(pot, q))["posture"]
    assert len(seen) == 1  # the second evaluation reuses the converted posture
    assert first.target.dtype == dtype and torch.equal(first.target, second.target)
    assert torch.equal(first.target[0], to(task.open_q, q))
    k = robot.joint_index("arm_4_joint")
    assert float(first.target[0, k]) == pytest.approx(1.2)  # the home arm posture


def test_bad_inputs(robot):
    q = configurations(robot, seed=11)
    pot = objects_near_hand(robot, q, 0.05)["sphere"]
    ctl = ReachGraspController(robot)
    with pytest.raises(ShapeError, match="approach"):
        ctl.step(pot, q, approach=torch.zeros(B, 2, dtype=torch.float64))
    with pytest.raises(ShapeError, match="velocity"):
        ctl.step(pot, q, velocity=torch.zeros(B, 3, dtype=torch.float64))
    two = Sphere(torch.zeros(2, 1, 3, dtype=torch.float64), 0.04)  # batch (2, 1): wrong
    with pytest.raises(ShapeError, match="potential"):
        ctl.step(two, q)
    with pytest.raises(ShapeError, match="q"):
        ctl.step(pot, q[:, :5])


def test_tip_scale_bad_inputs(robot):
    q = configurations(robot, seed=12)
    pot = objects_near_hand(robot, q, 0.05)["sphere"]
    ones = torch.ones(B, 3, dtype=torch.float64)
    fast = ReachGraspController(robot)
    ref = ReachGraspController(robot, tasks=default_tasks(robot, ControllerConfig()))
    for ctl in (fast, ref):  # the fused and the task-list path check alike
        with pytest.raises(ShapeError, match="tip_scale"):
            ctl.step(pot, q, tip_scale=ones[:, :2])
        with pytest.raises(ShapeError, match="tip_scale"):
            ctl.step(pot, q, tip_scale=ones[:2])
        with pytest.raises(DeviceDtypeError, match="tip_scale"):
            ctl.step(pot, q, tip_scale=ones.float())
        bad = ones.clone()
        bad[2, 1] = -0.5
        with pytest.raises(InputDataError, match="tip_scale"):
            ctl.step(pot, q, tip_scale=bad)
        bad[2, 1] = float("nan")
        with pytest.raises(InputDataError, match="tip_scale"):
            ctl.step(pot, q, tip_scale=bad)


def test_a_tip_with_a_small_tip_scale_stays_off_the_surface(robot):
    # From home onto a ball below the hand: with factor 1 every tip ends within a millimetre
    # of the surface; with 0.05 on the first tip (its pull 20 times weaker) that tip stays
    # more than 5 mm off while the other two arrive as before.
    q = robot.home(B)
    ball = objects_near_hand(robot, q, 0.03)["sphere"]
    tips = robot.index(*TIPS)
    start = ball.signed_distance(robot.forward(q, jacobian=False).pos[:, tips])
    assert float(start.min()) > 0.05
    ctl = ReachGraspController(robot)
    end = {}
    for s0 in (1.0, 0.05):
        scale = torch.ones(B, 3, dtype=torch.float64)
        scale[:, 0] = s0
        traj = rollout(ctl, ball, q, steps=15, stop_early=False, tip_scale=scale)
        end[s0] = ball.signed_distance(robot.forward(traj.final, jacobian=False).pos[:, tips])
    assert float(end[1.0].abs().max()) < 1e-3
    assert float(end[0.05][:, 0].min()) > 5e-3
    assert float(end[0.05][:, 1:].abs().max()) < 1e-3
