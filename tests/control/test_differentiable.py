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
from torch_gpis.control.robot import Robot
from torch_gpis.control.rollout import grasp_cost, grasp_metrics, rollout
from torch_gpis.gp.gpis import GPIS
from torch_gpis.gp.kernels import SquaredExponential
from torch_gpis.shapes import Sphere

B, STEPS, N_OBS = 2, 6, 16
WEIGHTS = ("palm", "tip", "align", "opposition", "posture")
EPS = 1e-6
RTOL = 1e-5


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


@pytest.fixture(scope="module")
def scene(robot):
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


@pytest.mark.parametrize(
    "group", [("points",), ("normals",), ("length_scale",), WEIGHTS], ids=lambda g: "+".join(g)
)
def test_gradient_matches_central_differences(robot, scene, group):
    x = inputs(scene)
    for k in group:
        x[k].requires_grad_(True)
    loss = evaluate(robot, scene, x)
    grads = torch.autograd.grad(loss, [x[k] for k in group])
    # Gradients exist and are not negligible: the test could fail.
    assert all(bool(torch.isfinite(g).all()) for g in grads)
    assert max(float(g.abs().max()) for g in grads) > 1e-3
    x = {k: v.detach() for k, v in x.items()}
    for seed in range(2):
        # A random direction, scaled per input (weights relatively, as log-parametrised).
        dirs = {k: torch.randn(x[k].shape, generator=gen(100 + seed), dtype=torch.float64)
                for k in group}  # fmt: skip
        if group == WEIGHTS:
            dirs = {k: d * x[k] for k, d in dirs.items()}
        if group == ("length_scale",):
            dirs = {k: d.abs() * 0.05 for k, d in dirs.items()}
        ad = sum(float((g * dirs[k]).sum()) for g, k in zip(grads, group, strict=True))
        plus = {**x, **{k: x[k] + EPS * dirs[k] for k in group}}
        minus = {**x, **{k: x[k] - EPS * dirs[k] for k in group}}
        fd = float(evaluate(robot, scene, plus) - evaluate(robot, scene, minus)) / (2 * EPS)
        assert abs(ad - fd) <= RTOL * abs(fd), (group, seed, ad, fd, abs(ad - fd) / abs(fd))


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
