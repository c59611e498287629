"""``torch.compile``: posterior predictions and the controller step equal eager execution.

The default tests use the ``aot_eager`` backend (dynamo tracing and AOT autograd, without
inductor's C++ code generation, which takes minutes on a small CPU); the inductor test is
``slow`` and runs only with ``TORCH_GPIS_TEST_INDUCTOR=1`` (it needs a C++ compiler). Value
checks (finiteness, factorisation status) break the graphs into pieces; the compiled call must
still give the eager numbers.
"""

from __future__ import annotations

import os

import pytest
import torch

from tests.helpers import gen
from torch_gpis.control import ReachGraspController
from torch_gpis.control.robot import Robot
from torch_gpis.gp.gpis import GPIS
from torch_gpis.gp.kernels import SquaredExponential
from torch_gpis.shapes import Sphere

B = 3


@pytest.fixture(autouse=True)
def fresh_dynamo():
    """Each test compiles from scratch (no guard or cache state carried between tests)."""
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


@pytest.fixture(scope="module")
def scene(robot):
    """Postures near home and a GP conditioned on a sphere 6 cm below each palm."""
    q = robot.home(B) + 0.1 * (torch.rand(B, robot.n_joints, generator=gen(11)) - 0.5).double()
    kin = robot.forward(q, jacobian=False)
    sphere = Sphere(kin.pos[:, 0] + 0.1 * kin.z[:, 0], 0.04)
    pts, nrm = sphere.sample_surface(30, generator=gen(12))
    gp = GPIS(SquaredExponential(length_scale=0.05, variance=1.0), prior_mean=1.0)
    post = gp.condition(pts, normals=nrm, point_noise=1e-4, normal_noise=2.7, normal_scale=3.0)
    return q, post, pts.mean(-2)


def check_predictions(robot, scene, backend):
    q, post, _ = scene
    x = robot.forward(q, jacobian=False).pos[:, :8].contiguous()
    for fn in (post.mean_and_grad, post.mean_grad_hess):
        compiled = torch.compile(fn, backend=backend)
        got, ref = compiled(x), fn(x)
        assert len(got) == len(ref)
        for a, b in zip(got, ref, strict=True):
            torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-12)
        # New query values reuse the compiled graph and still match.
        x2 = x + 0.01
        for a, b in zip(compiled(x2), fn(x2), strict=True):
            torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-12)


def check_steps(robot, scene, backend, steps=3):
    """A few compiled steps (velocity and damping carried over) against eager ones.

    Starting with a zero velocity and unit damping (what ``None`` means) keeps the call's
    structure the same from the first step on, so the step is compiled once.
    """
    q, post, approach = scene
    ctl = ReachGraspController(robot)
    compiled = torch.compile(ctl.step, backend=backend)
    qe, qc = q, q
    ve = vc = torch.zeros_like(q)
    se = sc = torch.ones_like(q[:, 0])
    for _ in range(steps):
        e = ctl.step(post, qe, ve, approach=approach, damping_scale=se)
        c = compiled(post, qc, vc, approach=approach, damping_scale=sc)
        torch.testing.assert_close(c.q, e.q, atol=1e-12, rtol=0)
        torch.testing.assert_close(c.tip_distance, e.tip_distance, atol=1e-12, rtol=1e-10)
        for k in e.costs:
            torch.testing.assert_close(c.costs[k], e.costs[k], atol=1e-12, rtol=1e-10)
        qe, ve, se = e.q, e.dq, e.damping_scale
        qc, vc, sc = c.q, c.dq, c.damping_scale
    assert float((qe - q).abs().max()) > 1e-3  # the robots moved


def test_posterior_predictions_compile(robot, scene):
    check_predictions(robot, scene, "aot_eager")


def test_controller_step_compiles(robot, scene):
    check_steps(robot, scene, "aot_eager")


@pytest.mark.slow
@pytest.mark.skipif(
    os.environ.get("TORCH_GPIS_TEST_INDUCTOR") != "1", reason="set TORCH_GPIS_TEST_INDUCTOR=1"
)
def test_inductor(robot, scene):
    check_predictions(robot, scene, "inductor")
    check_steps(robot, scene, "inductor", steps=2)
