"""Every Potential reports dim, batch_shape, dtype and device, also after .to()."""

import pytest
import torch

from tests.helpers import gen, randn
from torch_gpis import GPIS, SquaredExponential
from torch_gpis.gp.prior_mean import fit_ellipsoid
from torch_gpis.potential import Potential
from torch_gpis.shapes import (
    Box,
    ConcatPotential,
    Cylinder,
    OffsetPotential,
    RandomShape,
    Sphere,
)

F64 = torch.float64


def _posterior():
    x = randn(2, 6, 3, seed=1)
    n = x / x.norm(dim=-1, keepdim=True)
    return GPIS(SquaredExponential(0.7, 1.0)).condition(x, n)


def _ellipsoid():
    x = randn(4, 20, 3, seed=2)
    return fit_ellipsoid(x, torch.ones(4, 20, dtype=torch.bool), torch.full((4,), 0.2, dtype=F64))


# (factory, dim, batch_shape)
CASES = {
    "posterior": (_posterior, 3, (2,)),
    "ellipsoid": (_ellipsoid, 3, (4,)),
    "sphere": (lambda: Sphere(torch.zeros(3, 2, dtype=F64), 0.1), 2, (3,)),
    "box": (
        lambda: Box(torch.zeros(5, 3, dtype=F64), torch.full((3,), 0.05, dtype=F64), yaw=0.3),
        3,
        (5,),
    ),
    "cylinder": (
        lambda: Cylinder(torch.zeros(2, 1, 3, dtype=F64), 0.04, torch.full((4,), 0.06, dtype=F64)),
        3,
        (2, 4),
    ),
    "random": (
        lambda: RandomShape(3, 2, 0.5, num_features=64, generator=gen(0), dtype=F64),
        2,
        (3,),
    ),
    "concat": (
        lambda: ConcatPotential(
            [
                Sphere(torch.zeros(2, 3, dtype=F64), 0.1),
                Box(torch.ones(1, 3, dtype=F64), torch.full((1, 3), 0.1, dtype=F64)),
            ],
            [[0, 2], [1]],
        ),
        3,
        (3,),
    ),
    "offset": (lambda: OffsetPotential(Sphere(torch.zeros(2, 3, dtype=F64), 0.1), 0.05), 3, (2,)),
}


@pytest.mark.parametrize("name", list(CASES))
def test_protocol_properties_and_to(name):
    make, dim, batch = CASES[name]
    pot = make()
    assert isinstance(pot, Potential)
    assert pot.dim == dim
    assert pot.batch_shape == torch.Size(batch)
    assert pot.dtype == F64 and pot.device == torch.device("cpu")
    x = randn(*batch, 7, dim, seed=3) * 0.3
    f64 = pot.mean(x)
    assert f64.shape == torch.Size(batch) + (7,) and f64.dtype == F64

    moved = pot.to(dtype=torch.float32)
    assert moved.dtype == torch.float32 and pot.dtype == F64  # a copy: the original stays
    assert (moved.dim, moved.batch_shape, moved.device) == (dim, torch.Size(batch), pot.device)
    f32 = moved.mean(x.float())
    assert f32.dtype == torch.float32
    torch.testing.assert_close(f32.double(), f64, atol=2e-3, rtol=2e-3)
    back = moved.to(dtype=F64)
    assert back.dtype == F64
    torch.testing.assert_close(pot.to(device="cpu").mean(x), f64)


def test_protocol_is_required():
    class Partial(Potential):
        def mean_grad_hess(self, x):
            return x.sum(-1), x, x

    with pytest.raises(TypeError, match="abstract"):
        Partial()


def test_grid_dtype_follows_the_potential():
    from torch_gpis.geometry import volume

    ball = Sphere(torch.zeros(3, dtype=F64), 0.5)
    v64 = volume(ball, -1.0, 1.0, 16, dim=3)
    v32 = volume(ball.to(dtype=torch.float32), -1.0, 1.0, 16, dim=3)
    assert v64.dtype == F64 and v32.dtype == torch.float32
    torch.testing.assert_close(v32.double(), v64, atol=1e-5, rtol=1e-5)
