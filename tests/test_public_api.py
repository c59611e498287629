"""The stable public names (docs/conventions.md) import from the top-level package."""

import importlib

import torch

import torch_gpis

STABLE = ("GPIS", "LocalGPIS", "SquaredExponential", "Matern52", "Sphere", "Box", "Cylinder",
          "fit_shape", "Robot", "ReachGraspController")  # fmt: skip


def test_stable_names_import_from_the_top_level():
    for name in STABLE + tuple(torch_gpis.__all__):
        assert getattr(torch_gpis, name) is not None, name
    assert set(STABLE) <= set(torch_gpis.__all__) | set(dir(torch_gpis))


def test_lazy_names_are_the_subpackage_objects():
    control = importlib.import_module("torch_gpis.control")
    assert torch_gpis.ReachGraspController is control.ReachGraspController
    robot = torch_gpis.Robot()
    assert robot.urdf_path.is_file()
    q = robot.home(3, like=torch.zeros((), dtype=torch.float64))
    assert q.shape == (3, len(robot.joint_names))


def test_unknown_attribute_raises_attribute_error():
    try:
        torch_gpis.NoSuchThing  # noqa: B018
    except AttributeError as exc:
        assert "NoSuchThing" in str(exc)
    else:
        raise AssertionError("expected AttributeError")
