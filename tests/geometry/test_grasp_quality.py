import math

import pytest
import torch

from torch_gpis.errors import InputDataError, ShapeError
from torch_gpis.geometry.grasp_quality import epsilon_quality, force_closure, primitive_wrenches

D = torch.float64


def _ring(k: int, radius: float = 1.0, z: float = 0.0, phase: float = 0.0):
    """k contacts evenly on a horizontal circle of a sphere, inward normals."""
    a = phase + torch.arange(k, dtype=D) * (2 * math.pi / k)
    p = torch.stack([radius * a.cos(), radius * a.sin(), torch.full_like(a, z)], -1)
    return p, -p / p.norm(dim=-1, keepdim=True)


def _support_min(wr: torch.Tensor, n_dir: int, seed: int = 0) -> float:
    """min over sampled unit directions u of max_j u.w_j: an upper bound on epsilon."""
    u = torch.randn(n_dir, wr.shape[-1], dtype=D, generator=torch.Generator().manual_seed(seed))
    u = u / u.norm(dim=-1, keepdim=True)
    return float((u @ wr.T).amax(-1).min())


def test_planar_epsilon_equals_support_function_minimum():
    # Planar grasp of a disc: three contacts, friction 0.4; epsilon is the inradius of the
    # wrench hull, which the support function's minimum over directions approaches from above.
    a = torch.tensor([0.3, 2.2, 4.1], dtype=D)
    p = torch.stack([a.cos(), a.sin()], -1)
    n = -p
    eps = float(epsilon_quality(p, n, 0.4, center=torch.zeros(2, dtype=D), torque_scale=1.0))
    wr, _ = primitive_wrenches(p, n, 0.4, center=torch.zeros(2, dtype=D), torque_scale=1.0)
    upper = _support_min(wr, 200_000)
    assert eps > 0
    assert eps <= upper + 1e-12
    assert upper - eps < 5e-3 * max(eps, 1e-3) + 2e-3


def test_two_point_contacts_cannot_resist_torsion_about_their_axis():
    p, n = _ring(2)
    assert float(epsilon_quality(p, n, 0.8)) == 0.0  # 3-D: no torque about the contact axis
    assert not bool(force_closure(p, n, 0.8))
    # In the plane the same antipodal pair with friction is in force closure ...
    assert bool(force_closure(p[:, :2], n[:, :2], 0.8))
    # ... but not without friction.
    assert not bool(force_closure(p[:, :2], n[:, :2], 0.0))


def test_three_contacts_with_friction_close_and_quality_grows_with_friction():
    p, n = _ring(3)
    eps = [float(epsilon_quality(p, n, mu)) for mu in (0.0, 0.2, 0.5, 1.0)]
    assert eps[0] == 0.0  # frictionless point contacts on a sphere: no torque resistance
    assert 0 < eps[1] < eps[2] < eps[3]


def test_epsilon_is_translation_and_scale_invariant():
    p, n = _ring(4, z=0.2, phase=0.3)
    e0 = epsilon_quality(p, n, 0.5)
    shift = torch.tensor([0.4, -1.0, 2.0], dtype=D)
    torch.testing.assert_close(epsilon_quality(p + shift, n, 0.5), e0, atol=1e-10, rtol=1e-9)
    # torques are divided by the torque scale (largest contact distance): unit-free
    torch.testing.assert_close(epsilon_quality(0.05 * p, n, 0.5), e0, atol=1e-10, rtol=1e-9)


def test_batch_with_padding_equals_loop():
    p3, n3 = _ring(3)
    p4, n4 = _ring(4, phase=0.2)
    pts = torch.stack([torch.cat([p3, torch.full((1, 3), float("nan"), dtype=D)]), p4])
    nrm = torch.stack([torch.cat([n3, torch.full((1, 3), float("nan"), dtype=D)]), n4])
    mask = torch.tensor([[True, True, True, False], [True] * 4])
    eps = epsilon_quality(pts, nrm, 0.5, mask=mask)
    expected = torch.stack([epsilon_quality(p3, n3, 0.5), epsilon_quality(p4, n4, 0.5)])
    torch.testing.assert_close(eps, expected)
    assert eps.shape == (2,) and bool((eps > 0).all())


def test_too_few_contacts_give_zero():
    p, n = _ring(1)
    assert float(epsilon_quality(p, n, 1.0)) == 0.0
    assert float(epsilon_quality(p[:0], n[:0], 1.0)) == 0.0


def test_bad_input_names_the_argument():
    p, n = _ring(3)
    with pytest.raises(InputDataError, match="friction"):
        epsilon_quality(p, n, -0.1)
    with pytest.raises(ShapeError, match="normals"):
        epsilon_quality(p, n[:2], 0.5)
    with pytest.raises(InputDataError, match="finite"):
        epsilon_quality(p.clone().fill_(float("nan")), n, 0.5)
    with pytest.raises(ShapeError, match="2-D or 3-D"):
        epsilon_quality(torch.zeros(3, 4, dtype=D), torch.ones(3, 4, dtype=D), 0.5)
