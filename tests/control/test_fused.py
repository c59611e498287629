"""The fused step (all default tasks at once) against the step through the task variables."""

from __future__ import annotations

import pytest
import torch

from tests.control.test_controller import configurations, gp_near_hand, objects_near_hand
from tests.helpers import gen
from torch_gpis.control import ControllerConfig, ReachGraspController, default_tasks
from torch_gpis.control.robot import TIPS, Robot, point_rows


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


def pair(robot: Robot, cfg: ControllerConfig):
    """The fused controller and the reference one (same tasks, evaluated one by one)."""
    fast = ReachGraspController(robot, cfg)
    ref = ReachGraspController(robot, cfg, tasks=default_tasks(robot, cfg))
    assert fast.fused is not None and ref.fused is None
    return fast, ref


def assert_same_system(fast, ref, pot, q, approach, sites=None, site_scale=None, tip_scale=None):
    """The fused normal equations equal ``sum J^T rho J`` and ``sum J^T rho (y* - y)``."""
    evals = ref.evaluate(ref.context(pot, q, approach, sites, site_scale, tip_scale))
    jac = torch.cat([e.jac for e in evals.values()], 1)
    rho = torch.cat([e.precision for e in evals.values()], 1)
    err = torch.cat([e.target - e.value for e in evals.values()], 1)
    a_ref = jac.mT @ (rho.unsqueeze(-1) * jac)
    b_ref = (jac.mT @ (rho * err).unsqueeze(-1)).squeeze(-1)
    kin = fast.robot.kinematics(q)
    fgh = pot.mean_grad_hess(kin.pos[:, fast.field_points])
    a, b, *_ = fast.fused.normal_equations(q, kin, fgh, approach, sites, site_scale, tip_scale)
    scale = a_ref.abs().amax((-1, -2), keepdim=True)
    torch.testing.assert_close(a / scale, a_ref / scale, atol=1e-14, rtol=0)
    torch.testing.assert_close(b / scale[..., 0], b_ref / scale[..., 0], atol=1e-14, rtol=0)


def assert_same_step(fast, ref, pot, q, atol=1e-11, **kw):
    """Same step and diagnostics; ``atol`` on joints allows for the solve's conditioning.

    (1e-11 rad: MKL's reproducible mode, which tests/conftest.py sets, rounds differently from
    its default paths, and one joint of a sphere step differed by 1.07e-12.)
    """
    assert_same_system(fast, ref, pot, q, kw.get("approach"), kw.get("sites"),
                       kw.get("site_scale"), kw.get("tip_scale"))  # fmt: skip
    a, b = fast.step(pot, q, **kw), ref.step(pot, q, **kw)
    tol = {"atol": 1e-12, "rtol": 1e-9}
    for name in ("q", "dq"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), atol=atol, rtol=0)
    for name in ("tip_distance", "damping_scale"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), **tol, msg=name)
    assert a.errors.keys() == b.errors.keys() and a.costs.keys() == b.costs.keys()
    for k in b.costs:
        torch.testing.assert_close(a.costs[k], b.costs[k], **tol, msg=k)
        torch.testing.assert_close(a.errors[k], b.errors[k], **tol, msg=k)
    # The test must exercise the solve: the step moves and no task is idle everywhere.
    assert float(a.dq.abs().max()) > 1e-4
    return a


@pytest.mark.parametrize("shape", ["sphere", "box"])
@pytest.mark.parametrize("distance", [0.01, 0.1])
def test_fused_step_equals_task_variables_parametric(robot, shape, distance):
    q = configurations(robot, seed=20)
    kin = robot.forward(q, jacobian=False)
    pot = objects_near_hand(robot, q, distance)[shape]
    # Table just under the lowest probe, soft and hard hinges, both step forms.
    for width, dynamic in ((0.003, True), (0.0, False)):
        cfg = ControllerConfig(
            table_height=float(kin.pos[..., 2].min()) - 0.004,
            contact_width=width,
            joint_width=0.02 if width else 0.0,
            dynamic=dynamic,
            max_step=1e3 if width else 0.05,
        )
        fast, ref = pair(robot, cfg)
        v = 0.01 * torch.randn(q.shape, generator=gen(21), dtype=torch.float64)
        scale = 1.0 + torch.rand(q.shape[0], generator=gen(22), dtype=torch.float64)
        approach = pot.center + torch.tensor([0.02, -0.01, 0.0], dtype=torch.float64)
        assert_same_step(fast, ref, pot, q)
        res = assert_same_step(
            fast, ref, pot, q, velocity=v, approach=approach, damping_scale=scale
        )
        assert float(res.costs["table"].max()) > 0 and float(res.costs["joint_limits"].max()) > 0


def test_fused_step_equals_task_variables_gp(robot):
    q = configurations(robot, seed=23)
    post = gp_near_hand(robot, q)
    fast, ref = pair(robot, ControllerConfig())
    v = 0.01 * torch.randn(q.shape, generator=gen(24), dtype=torch.float64)
    approach = post.blocks[0].points.mean(-2)
    # A GP's Hessians (~1e2) make the system stiffer: round-off differences in the sums reach the
    # joints amplified by its condition number (the systems themselves agree to 1e-14).
    assert_same_step(fast, ref, post, q, atol=1e-7)
    res = assert_same_step(fast, ref, post, q, atol=1e-7, velocity=v, approach=approach)
    assert float(res.costs["object"].max()) > 0 and float(res.costs["tip_potential"].max()) > 0


def test_fused_step_float32(robot):
    q = configurations(robot, seed=25)
    pot = objects_near_hand(robot, q, 0.03)["sphere"]
    fast, ref = pair(robot, ControllerConfig())
    p32 = type(pot)(pot.center.float(), 0.04)
    a, b = fast.step(p32, q.float()), ref.step(p32, q.float())
    assert a.q.dtype == torch.float32
    torch.testing.assert_close(a.q, b.q, atol=1e-4, rtol=0)  # float32 solve of a stiff system


def test_kinematic_tree_against_pytorch_kinematics(robot):
    # Points, z axes and joint twists of the reduced tree against pytorch-kinematics' frames.
    lo, hi = robot.limits()
    q = lo + (hi - lo) * torch.rand(7, robot.n_joints, generator=gen(26), dtype=torch.float64)
    kin = robot.kinematics(q)
    ref = robot.forward(q, jacobian=False, autograd=True)  # positions from pytorch-kinematics
    torch.testing.assert_close(kin.pos, ref.pos, atol=1e-12, rtol=0)
    torch.testing.assert_close(kin.z, ref.z, atol=1e-12, rtol=0)
    T = robot.frames(q)  # (F, B, 4, 4)
    chain = robot._chain(q.dtype, q.device)
    tree = robot.tree(q)
    frame_of_joint = {int(j): f for f, j in enumerate(chain.joint_indices.tolist()) if j >= 0}
    for i, j in enumerate(tree.order):
        tf = T[frame_of_joint[j]]
        z = tf[:, :3, :3] @ chain.axes[j].to(q)
        torch.testing.assert_close(kin.twist[:, :3, i], z, atol=1e-12, rtol=0)
        m = torch.linalg.cross(tf[:, :3, 3], z)
        torch.testing.assert_close(kin.twist[:, 3:, i], m, atol=1e-12, rtol=0)


def test_point_rows_are_weighted_jacobians(robot):
    q = configurations(robot, seed=27)
    kin = robot.forward(q)
    n = 9
    pts = torch.randint(0, len(robot.points), (n,), generator=gen(28))
    c = torch.randn(q.shape[0], n, 3, generator=gen(29), dtype=torch.float64)
    d = torch.randn(q.shape[0], n, 3, generator=gen(30), dtype=torch.float64)
    tree = robot.tree(q)
    cd = torch.stack([c.mT, d.mT], 1)
    rows = point_rows(kin, tree.mask[pts], kin.frames[..., pts], cd) @ tree.coupling
    ref = (c.unsqueeze(-1) * kin.jac_pos[:, pts]).sum(-2)
    ref = ref + (d.unsqueeze(-1) * kin.jac_z[:, pts]).sum(-2)
    torch.testing.assert_close(rows, ref, atol=1e-12, rtol=1e-10)


def tip_sites(robot: Robot, q: torch.Tensor, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Sites a few centimetres from the tips and per-robot scales (one robot's sites off)."""
    tips = robot.forward(q, jacobian=False).pos[:, robot.index(*TIPS)]
    sites = tips + 0.03 * torch.randn(tips.shape, generator=gen(seed), dtype=torch.float64)
    scale = torch.rand(q.shape[0], generator=gen(seed + 1), dtype=torch.float64) + 0.5
    scale[0] = 0.0
    return sites, scale


def potential_near_hand(robot: Robot, q: torch.Tensor, source: str, shape: str):
    """A GP (``source`` "gp") or a parametric ``shape`` near the hand, and the step tolerance."""
    if source == "gp":
        return gp_near_hand(robot, q), 1e-7
    return objects_near_hand(robot, q, 0.02)[shape], 1e-12


@pytest.mark.parametrize("source", ["parametric", "gp"])
def test_fused_step_equals_task_variables_with_sites(robot, source):
    q = configurations(robot, seed=31)
    pot, atol = potential_near_hand(robot, q, source, "box")
    fast, ref = pair(robot, ControllerConfig())
    sites, scale = tip_sites(robot, q, 32)
    v = 0.01 * torch.randn(q.shape, generator=gen(33), dtype=torch.float64)
    kw = {"velocity": v, "sites": sites, "site_scale": scale}
    res = assert_same_step(fast, ref, pot, q, atol=atol, **kw)
    # The sites act: the cost is positive where the scale is, zero where it is 0 ...
    assert float(res.costs["tip_site"][1:].min()) > 0 and float(res.costs["tip_site"][0]) == 0
    # ... and change the step; a robot with scale 0 steps as without sites, to the last bit.
    plain = fast.step(pot, q, velocity=v)
    assert float((res.dq[1:] - plain.dq[1:]).abs().max()) > 1e-4
    assert torch.equal(res.dq[0], plain.dq[0])
    assert float(plain.costs["tip_site"].abs().max()) == 0.0


def test_fused_system_with_sites(robot):
    q = configurations(robot, seed=34)
    pot = objects_near_hand(robot, q, 0.01)["sphere"]
    fast, ref = pair(robot, ControllerConfig())
    assert_same_system(fast, ref, pot, q, None, *tip_sites(robot, q, 35))


def tip_scales(q: torch.Tensor, seed: int) -> torch.Tensor:
    """Per-tip precision factors in [0, 1] `(B, 3)`: robot 0 all ones, robot 1 one tip off."""
    scale = torch.rand(q.shape[0], 3, generator=gen(seed), dtype=torch.float64)
    scale[0] = 1.0
    scale[1, 0] = 0.0
    return scale


@pytest.mark.parametrize("source", ["parametric", "gp"])
def test_fused_step_equals_task_variables_with_tip_scale(robot, source):
    q = configurations(robot, seed=36)
    pot, atol = potential_near_hand(robot, q, source, "sphere")
    fast, ref = pair(robot, ControllerConfig())
    v = 0.01 * torch.randn(q.shape, generator=gen(37), dtype=torch.float64)
    tip = tip_scales(q, 38)
    res = assert_same_step(fast, ref, pot, q, atol=atol, velocity=v, tip_scale=tip)
    # With sites as well (the site rows keep their own scale: tip_scale leaves them alone).
    sites, site_scale = tip_sites(robot, q, 39)
    both = assert_same_step(fast, ref, pot, q, atol=atol, velocity=v, tip_scale=tip,
                            sites=sites, site_scale=site_scale)  # fmt: skip
    plain_sites = fast.step(pot, q, velocity=v, sites=sites, site_scale=site_scale)
    assert torch.equal(both.costs["tip_site"], plain_sites.costs["tip_site"])
    # The factor acts: the step changes where it is below 1, and robot 0 (all ones) steps as
    # without it, to the last bit, in both paths.
    for ctl in (fast, ref):
        plain = ctl.step(pot, q, velocity=v)
        scaled = ctl.step(pot, q, velocity=v, tip_scale=tip)
        assert float((scaled.dq[1:] - plain.dq[1:]).abs().amax(-1).min()) > 1e-6
        assert torch.equal(scaled.dq[0], plain.dq[0])
        assert torch.equal(ctl.step(pot, q, velocity=v, tip_scale=torch.ones_like(tip)).dq,
                           plain.dq)  # fmt: skip
    # The costs are the plain ones times the factor, tip by tip (robot 1's tip 0 is off).
    plain = fast.step(pot, q, velocity=v)
    kin = robot.kinematics(q)
    f = pot.mean_grad_hess(kin.pos[:, fast.field_points])[0][:, 1:4]
    per_tip = 30.0 * (1.0 - f).clamp_min(0.0) * res.tip_distance.square()
    torch.testing.assert_close(per_tip.sum(-1), plain.costs["tip_potential"], atol=1e-14, rtol=1e-9)
    torch.testing.assert_close((per_tip * tip).sum(-1), res.costs["tip_potential"], atol=1e-14,
                               rtol=1e-9)  # fmt: skip


def test_fused_system_with_tip_scale(robot):
    q = configurations(robot, seed=40)
    pot = objects_near_hand(robot, q, 0.01)["box"]
    fast, ref = pair(robot, ControllerConfig())
    assert_same_system(fast, ref, pot, q, None, tip_scale=tip_scales(q, 41))
