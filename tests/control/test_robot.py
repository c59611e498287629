"""Tests of the robot: URDF, batched kinematics, Jacobians, coupled knuckle, errors."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import pytest
import pytorch_kinematics as pk
import torch

from tests.helpers import TOL, gen
from torch_gpis.control.robot import DEFAULT_URDF, PADS, TIPS, Robot
from torch_gpis.errors import InputDataError, ShapeError


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


def random_q(robot: Robot, batch: int, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    lo, hi = robot.limits()
    u = torch.rand(batch, robot.n_joints, generator=gen(seed), dtype=torch.float64)
    # Stay a little inside the limits so that central differences do not cross them.
    return (lo + 0.02 + u * (hi - lo - 0.04)).to(dtype)


def fd_jacobians(robot: Robot, q: torch.Tensor, eps: float = 1e-6):
    cols_p, cols_z = [], []
    for j in range(robot.n_joints):
        dq = torch.zeros_like(q)
        dq[:, j] = eps
        kp = robot.forward(q + dq, jacobian=False)
        km = robot.forward(q - dq, jacobian=False)
        cols_p.append((kp.pos - km.pos) / (2 * eps))
        cols_z.append((kp.z - km.z) / (2 * eps))
    return torch.stack(cols_p, -1), torch.stack(cols_z, -1)


def test_urdf_structure():
    root = ET.parse(DEFAULT_URDF).getroot()
    links = root.findall("link")
    assert len(links) >= 29
    for link in links:
        mass = link.find("inertial/mass")
        assert mass is not None and float(mass.get("value")) > 0, link.get("name")
        inertia = link.find("inertial/inertia")
        assert all(float(inertia.get(a)) > 0 for a in ("ixx", "iyy", "izz")), link.get("name")
    revolute = [j for j in root.findall("joint") if j.get("type") == "revolute"]
    assert len(revolute) == 15
    mimic = [j for j in revolute if j.find("mimic") is not None]
    assert [j.get("name") for j in mimic] == ["f2_knuckle_joint"]
    names = {link.get("name") for link in links}
    for f in ("f1", "f2", "f3"):
        assert {f"{f}_tip", f"{f}_proximal_pad", f"{f}_distal_pad"} <= names


def test_joint_bookkeeping(robot):
    assert robot.n_joints == 14
    assert "f2_knuckle_joint" not in robot.joint_names
    lo, hi = robot.limits()
    k = robot.joint_index("knuckle_joint")
    torch.testing.assert_close(lo[k], torch.tensor(0.0, dtype=torch.float64), atol=1e-6, rtol=0)
    torch.testing.assert_close(hi[k], torch.tensor(math.pi / 2, dtype=torch.float64))
    q = random_q(robot, 3)
    theta = robot.to_urdf(q)
    i1, i2 = (robot.urdf_joint_names.index(n) for n in ("knuckle_joint", "f2_knuckle_joint"))
    torch.testing.assert_close(theta[:, i2], -theta[:, i1])
    torch.testing.assert_close(theta[:, i1], q[:, k])


def test_hand_geometry(robot):
    q = robot.home(1)
    for f in ("f1", "f2", "f3"):
        # Proximal + distal = 0 keeps every tip normal in the palm plane, facing the centre.
        q[:, robot.joint_index(f"{f}_proximal_joint")] = 0.7
        q[:, robot.joint_index(f"{f}_distal_joint")] = -0.7
    kin = robot.forward(q, jacobian=False)
    knuckles = kin.pos[0, robot.index("f1_knuckle", "f2_knuckle", "f3_knuckle")]
    sides = torch.stack([(knuckles[a] - knuckles[b]).norm() for a, b in ((0, 1), (1, 2), (0, 2))])
    torch.testing.assert_close(
        sides, torch.full((3,), 0.066, dtype=torch.float64), atol=1e-6, rtol=0
    )
    # Unit axes, and at knuckle pi/3 with equal flexion the three tip normals cancel.
    torch.testing.assert_close(kin.z.norm(dim=-1), torch.ones(kin.z.shape[:2], dtype=torch.float64))
    opp = kin.z[0, robot.index(*TIPS)].sum(0).norm()
    torch.testing.assert_close(opp, torch.tensor(0.0, dtype=torch.float64), atol=1e-6, rtol=0)


@pytest.mark.parametrize("batch", [1, 64])
def test_jacobians_match_finite_differences(robot, batch):
    q = random_q(robot, batch, seed=batch)
    kin = robot.forward(q)
    jp, jz = fd_jacobians(robot, q)
    torch.testing.assert_close(kin.jac_pos, jp, atol=1e-8, rtol=1e-6)
    torch.testing.assert_close(kin.jac_z, jz, atol=1e-8, rtol=1e-6)
    # The coupled knuckle moves f1 and f2 in opposite directions and not the thumb.
    k = robot.joint_index("knuckle_joint")
    assert float(kin.jac_pos[:, robot.index("f1_tip")[0], :, k].norm()) > 1e-3
    assert float(kin.jac_pos[:, robot.index("f2_tip")[0], :, k].norm()) > 1e-3
    assert float(kin.jac_pos[:, robot.index("f3_tip")[0], :, k].abs().max()) == 0.0


@pytest.mark.parametrize("batch", [1, 64])
def test_jacobians_match_autograd(robot, batch):
    # Plain autograd through pytorch-kinematics' FK graph (its default analytical backward is
    # bypassed), for the palm, the tips (and pads): every joint and the mimic knuckle.
    sel = robot.index("palm", *TIPS) if batch > 1 else robot.index("palm", *TIPS, *PADS)
    q = random_q(robot, batch, seed=10 + batch).requires_grad_(True)
    kin = robot.forward(q, autograd=True)
    flat = torch.cat([kin.pos[:, sel], kin.z[:, sel]], dim=1).reshape(batch, -1)
    n = flat.shape[1]
    basis = torch.eye(n, dtype=q.dtype)[:, None, :].expand(n, batch, n)
    (g,) = torch.autograd.grad(flat, q, grad_outputs=basis, is_grads_batched=True)
    jac = g.permute(1, 0, 2).reshape(batch, 2 * len(sel), 3, robot.n_joints)
    ref = robot.forward(q.detach())
    expected = torch.cat([ref.jac_pos[:, sel], ref.jac_z[:, sel]], 1)
    torch.testing.assert_close(jac, expected, **TOL[torch.float64])


def test_against_pytorch_kinematics_serial_chain(robot):
    # f1 has no mimic joint on its path, so pytorch-kinematics' own serial Jacobian applies.
    chain = pk.build_serial_chain_from_urdf(DEFAULT_URDF.read_text(), "f1_tip").to(
        dtype=torch.float64
    )
    names = chain.get_joint_parameter_names()
    cols = [robot.joint_index(n) for n in names]
    q = random_q(robot, 8, seed=3)
    j_pk = chain.jacobian(q[:, cols])
    kin = robot.forward(q)
    i = robot.index("f1_tip")[0]
    torch.testing.assert_close(kin.jac_pos[:, i][..., cols], j_pk[:, :3], **TOL[torch.float64])
    pos_pk = chain.forward_kinematics(q[:, cols]).get_matrix()[:, :3, 3]
    torch.testing.assert_close(kin.pos[:, i], pos_pk, **TOL[torch.float64])


def test_float32_and_batch_equals_loop(robot):
    q = random_q(robot, 5, seed=4)
    k64 = robot.forward(q)
    k32 = robot.forward(q.float())
    assert k32.pos.dtype == torch.float32 and k32.jac_pos.dtype == torch.float32
    torch.testing.assert_close(k32.pos.double(), k64.pos, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(k32.jac_z.double(), k64.jac_z, atol=1e-5, rtol=1e-5)
    singles = [robot.forward(q[i : i + 1]) for i in range(5)]
    torch.testing.assert_close(torch.cat([s.jac_pos for s in singles]), k64.jac_pos)


def _base_buffers(robot: Robot) -> list[torch.Tensor]:
    """The float64/int64 CPU constants that :meth:`Robot.buffers` converts."""
    return [robot._lower, robot._upper, robot._coupling, robot._offset, robot.radius,
            robot._home, robot._point_frame, robot._point_offset, robot._jac_points,
            robot._jac_cd, robot._segments]  # fmt: skip


def _all_outputs(robot: Robot, q: torch.Tensor) -> list[torch.Tensor]:
    k = robot.forward(q)
    ka = robot.forward(q.clone().requires_grad_(True), autograd=True)
    return [k.pos, k.z, k.jac_pos, k.jac_z, ka.pos.detach(), ka.z.detach(), ka.jac_pos,
            *robot.limits(q), *robot.coupling(q), robot.radii(q), robot.home(3, like=q),
            robot.skeleton(q), robot.to_urdf(q)]  # fmt: skip


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_constant_buffers_are_converted_once(dtype, monkeypatch):
    robot = Robot()  # a fresh cache
    q = random_q(robot, 4, seed=7, dtype=dtype)
    base = _base_buffers(robot)
    ids = {id(t) for t in base}
    conversions = []
    to = torch.Tensor.to

    def spy(self, *args, **kwargs):
        if id(self) in ids:
            conversions.append(self.shape)
        return to(self, *args, **kwargs)

    monkeypatch.setattr(torch.Tensor, "to", spy)
    first = _all_outputs(robot, q)
    assert len(conversions) == len(base)  # each constant converted exactly once
    b = robot.buffers(q)
    conversions.clear()
    second = _all_outputs(robot, q)
    assert conversions == []  # the second pass converts none
    assert robot.buffers(q) is b and list(robot._buffers) == [(dtype, q.device)]
    lo, hi = robot.limits(q)
    c, c0 = robot.coupling(q)
    assert lo is b.lower and hi is b.upper and c is b.coupling and c0 is b.offset
    assert robot.radii(q) is b.radius
    # The cached values are exactly the per-call conversions they replace, on q's dtype ...
    cached = (b.lower, b.upper, b.coupling, b.offset, b.radius, b.home, b.point_offset)
    for t, ref in zip(cached, base[:6] + [robot._point_offset], strict=True):
        assert t.dtype == dtype and torch.equal(t, to(ref, q))
    assert torch.equal(b.jac_cd, to(robot._jac_cd, q).permute(1, 2, 0))
    for t in (b.point_frame, b.jac_points, b.segments):
        assert t.dtype == torch.long
    # ... so every output is bit-identical from call to call (and typed like q).
    for x, y in zip(first, second, strict=True):
        assert x.dtype == dtype
        assert torch.equal(x, y)
    # The Jacobians still agree with finite differences of the positions.
    if dtype == torch.float64:
        jp, jz = fd_jacobians(robot, q)
        torch.testing.assert_close(first[2], jp, atol=1e-8, rtol=1e-6)


def test_home_is_fresh_and_limits_without_like_are_copies(robot):
    q = robot.home(like=torch.zeros((), dtype=torch.float32))
    ref = q.clone()
    q += 1.0  # must not leak into the cached posture
    torch.testing.assert_close(robot.home(like=q), ref, atol=0, rtol=0)
    k = robot.joint_index("arm_4_joint")
    assert float(robot.home()[k]) == 1.2 and robot.home().dtype == torch.float64
    lo, _ = robot.limits()
    lo -= 10.0
    assert float(robot.limits()[0].min()) > -10.0
    with pytest.raises(TypeError, match="like"):
        robot.limits(torch.zeros(1, dtype=torch.long))


def test_errors(robot, tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.urdf"):
        Robot(tmp_path / "nope.urdf")
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'><joint></robot")
    with pytest.raises(InputDataError, match="bad.urdf"):
        Robot(bad)
    with pytest.raises(ShapeError, match="q"):
        robot.forward(torch.zeros(2, 15, dtype=torch.float64))
    with pytest.raises(TypeError, match="q"):
        robot.forward(torch.zeros(2, 14, dtype=torch.long))
    with pytest.raises(InputDataError, match="q"):
        robot.forward(torch.full((1, 14), float("nan"), dtype=torch.float64))
