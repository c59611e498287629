"""Gradients through the controller: a differentiable rollout against central finite differences.

A final grasp cost after a fixed number of steps is differentiated with respect to the GP's
observations (points, normals), its length scale and the controller's task precisions; every
gradient is checked along random directions against central differences in float64.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from tests.helpers import gen
from torch_gpis.control import ControllerConfig, ReachGraspController
from torch_gpis.control.robot import TIPS, Robot
from torch_gpis.control.rollout import grasp_cost, grasp_metrics, rollout
from torch_gpis.gp.gpis import GPIS
from torch_gpis.gp.kernels import SquaredExponential
from torch_gpis.shapes import Sphere
from torch_gpis.shapes.combinators import OffsetPotential

B, STEPS, N_OBS = 2, 6, 16
WEIGHTS = ("palm", "tip", "align", "opposition", "posture")
EPS = 1e-6
RTOL = 1e-5


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


@pytest.fixture(scope="module")
def scene(robot):
    return make_scene(robot)


def make_scene(robot):
    """Start postures near home, a sphere 6 cm below each palm, and observations of it."""
    q0 = robot.home(B) + 0.1 * (torch.rand(B, robot.n_joints, generator=gen(3)) - 0.5).double()
    kin = robot.forward(q0, jacobian=False)
    sphere = Sphere(kin.pos[:, 0] + 0.1 * kin.z[:, 0], 0.04)
    points, normals = sphere.sample_surface(N_OBS, generator=gen(4))
    return q0, sphere, points, normals


def final_cost(robot, scene, points, normals, length_scale, weights, steps=STEPS):
    """Summed grasp cost of the final postures of a differentiable rollout."""
    q0, sphere, _, _ = scene
    gp = GPIS(SquaredExponential(length_scale=length_scale, variance=1.0), prior_mean=1.0)
    post = gp.condition(
        points, normals=normals, point_noise=1e-4, normal_noise=2.7, normal_scale=3.0
    )
    cfg = ControllerConfig(**weights)
    traj = rollout(ReachGraspController(robot, cfg), post, q0, steps=steps, differentiable=True)
    return grasp_cost(grasp_metrics(robot, sphere, traj.final)).sum(), traj


def inputs(scene):
    _, _, points, normals = scene
    ls = torch.tensor(0.05, dtype=torch.float64)
    w = {
        k: torch.tensor(float(getattr(ControllerConfig(), k)), dtype=torch.float64) for k in WEIGHTS
    }
    return {"points": points.clone(), "normals": normals.clone(), "length_scale": ls, **w}


def evaluate(robot, scene, x):
    weights = {k: x[k] for k in WEIGHTS}
    # The GP takes unit normals: differentiate through their normalisation.
    normals = x["normals"] / x["normals"].norm(dim=-1, keepdim=True)
    return final_cost(robot, scene, x["points"], normals, x["length_scale"], weights)[0]


def gradient_checks(robot, scene, group, seeds=(0, 1)) -> list[tuple[float, float]]:
    """Autograd against central differences along random directions of the inputs ``group``.

    Returns ``(autograd, finite difference)`` directional derivatives, one pair per seed.
    """
    x = inputs(scene)
    for k in group:
        x[k].requires_grad_(True)
    loss = evaluate(robot, scene, x)
    grads = torch.autograd.grad(loss, [x[k] for k in group])
    # Gradients exist and are not negligible: the check could fail.
    assert all(bool(torch.isfinite(g).all()) for g in grads)
    assert max(float(g.abs().max()) for g in grads) > 1e-3
    x = {k: v.detach() for k, v in x.items()}
    out = []
    for seed in seeds:
        g = gen(100 + seed)
        dirs = {k: torch.randn(x[k].shape, generator=g, dtype=torch.float64) for k in group}
        if group == WEIGHTS:  # relative steps, as for log-parametrised weights
            dirs = {k: d * x[k] for k, d in dirs.items()}
        if group == ("length_scale",):
            dirs = {k: d.abs() * 0.05 for k, d in dirs.items()}
        out.append(directional(robot, scene, x, grads, group, dirs))
    return out


@pytest.mark.parametrize(
    "group", [("points",), ("normals",), ("length_scale",), WEIGHTS], ids=lambda g: "+".join(g)
)
def test_gradient_matches_central_differences(robot, scene, group):
    for ad, fd in gradient_checks(robot, scene, group):
        assert abs(ad - fd) <= RTOL * abs(fd), (group, ad, fd, abs(ad - fd) / abs(fd))


def directional(robot, scene, x, grads, group, dirs) -> tuple[float, float]:
    """The autograd directional derivative along ``dirs`` and its central difference."""
    ad = sum(float((g * dirs[k]).sum()) for g, k in zip(grads, group, strict=True))
    plus = {**x, **{k: x[k] + EPS * dirs[k] for k in group}}
    minus = {**x, **{k: x[k] - EPS * dirs[k] for k in group}}
    fd = float(evaluate(robot, scene, plus) - evaluate(robot, scene, minus)) / (2 * EPS)
    return ad, fd


def test_differentiable_rollout_equals_plain_one(robot, scene):
    """Keeping the graph changes nothing: same trajectory as the plain rollout (no robot
    converges within the budget, so freezing does not apply) and as float weights."""
    q0, sphere, points, normals = scene
    x = inputs(scene)
    loss, traj = final_cost(robot, scene, points, normals, 0.05, {k: x[k] for k in WEIGHTS})
    gp = GPIS(SquaredExponential(length_scale=0.05, variance=1.0), prior_mean=1.0)
    post = gp.condition(
        points, normals=normals, point_noise=1e-4, normal_noise=2.7, normal_scale=3.0
    )
    plain = rollout(ReachGraspController(robot), post, q0, steps=STEPS)
    assert not bool(plain.converged.any()) and plain.q.shape == traj.q.shape
    torch.testing.assert_close(traj.q, plain.q, atol=0, rtol=0)
    assert float((traj.q[-1] - traj.q[0]).abs().max()) > 1e-2  # the robots moved


def test_differentiable_rollout_runs_every_step(robot):
    """No early stop and no freezing: converged robots keep stepping in the graph."""
    q0 = robot.home(1).double()
    kin = robot.forward(q0, jacobian=False)
    sphere = Sphere(kin.pos[:, 0] + 0.1 * kin.z[:, 0], 0.04)
    ctl = ReachGraspController(robot, dataclasses.replace(ControllerConfig()))
    plain = rollout(ctl, sphere, q0, steps=400)
    assert bool(plain.converged.all()) and plain.q.shape[0] < 401
    q0g = q0.clone().requires_grad_(True)
    diff = rollout(ctl, sphere, q0g, steps=int(plain.steps[0]) + 5, differentiable=True)
    assert diff.q.shape[0] == int(plain.steps[0]) + 6 and diff.q.requires_grad
    (g,) = torch.autograd.grad(diff.final.sum(), q0g)
    assert bool(torch.isfinite(g).all())


def test_gradient_where_a_precision_is_clamped_to_zero(robot):
    """Fingertips beyond ``f = 1`` have precision exactly 0 (clamped): the gradients with
    respect to the object and the weights stay finite (no ``0 * inf`` from the square root of
    the precision) and match central differences."""
    q0 = robot.home(2).double()
    kin = robot.forward(q0, jacobian=False)
    centre = kin.pos[:, 0] + 0.1 * kin.z[:, 0]
    tip = torch.tensor(30.0, dtype=torch.float64)

    def cost(c, w):
        ctl = ReachGraspController(robot, ControllerConfig(tip=w, align=w / 3000))
        traj = rollout(
            ctl, OffsetPotential(Sphere(c, 0.04), -0.8), q0, steps=3, differentiable=True
        )
        return grasp_cost(grasp_metrics(robot, Sphere(c, 0.04), traj.final)).sum()

    f = OffsetPotential(Sphere(centre, 0.04), -0.8).mean(kin.pos[:, robot.index(*TIPS)])
    assert bool((f > 1).all())  # every tip precision is clamped to 0 at the start
    c, w = centre.clone().requires_grad_(True), tip.clone().requires_grad_(True)
    grads = torch.autograd.grad(cost(c, w), (c, w))
    assert all(bool(torch.isfinite(g).all()) for g in grads)
    assert float(grads[0].abs().max()) > 1e-3
    d = torch.randn(c.shape, generator=gen(7), dtype=torch.float64)
    fd = float(cost(centre + EPS * d, tip) - cost(centre - EPS * d, tip)) / (2 * EPS)
    ad = float((grads[0] * d).sum())
    assert abs(ad - fd) <= RTOL * abs(fd), (ad, fd)
