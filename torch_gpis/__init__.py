"""torch_gpis: Gaussian process implicit surfaces for shape estimation and grasping.

The main entry points of every stage of the data flow (sensing -> GP -> shapes -> geometry ->
control); the simulator (``torch_gpis.sim``), the evaluation (``torch_gpis.evaluation``) and the
experiments need optional extras and are imported from their subpackages.

The control names (``Robot``, ``ReachGraspController``, ...) are imported on first use: they
pull in pytorch-kinematics, which costs seconds, and the GP alone does not need it.
"""

from __future__ import annotations

import importlib
from typing import Any

from torch_gpis.errors import (
    ArgumentTypeError,
    DeviceDtypeError,
    GPISError,
    InputDataError,
    NotPSDError,
    NumericalWarning,
    ShapeError,
)
from torch_gpis.geometry import iou, similarity
from torch_gpis.geometry.grasp_quality import epsilon_quality, force_closure
from torch_gpis.gp import (
    GPIS,
    EstimatorConfig,
    FitConfig,
    FitResult,
    LocalGPIS,
    Matern52,
    Posterior,
    SquaredExponential,
    StationaryKernel,
    fit_hyperparameters,
    fit_shape,
)
from torch_gpis.potential import Potential
from torch_gpis.sensing import Observations, fuse, laser, stereo, tactile
from torch_gpis.shapes import Box, Cylinder, RandomShape, Sphere

__all__ = [
    "GPIS",
    "ArgumentTypeError",
    "Box",
    "ControllerConfig",
    "Cylinder",
    "DeviceDtypeError",
    "EstimatorConfig",
    "FitConfig",
    "FitResult",
    "GPISError",
    "InputDataError",
    "LocalGPIS",
    "Matern52",
    "NotPSDError",
    "NumericalWarning",
    "Observations",
    "Posterior",
    "Potential",
    "RandomShape",
    "ReachGraspController",
    "Robot",
    "ShapeError",
    "Sphere",
    "SquaredExponential",
    "StationaryKernel",
    "epsilon_quality",
    "fit_hyperparameters",
    "fit_shape",
    "force_closure",
    "fuse",
    "grasp_metrics",
    "iou",
    "laser",
    "rollout",
    "similarity",
    "stereo",
    "tactile",
]
__version__ = "0.1.0"

# name -> module it lives in (imported on first access, PEP 562)
_LAZY = {
    "ControllerConfig": "torch_gpis.control.controller",
    "ReachGraspController": "torch_gpis.control.controller",
    "Robot": "torch_gpis.control.robot",
    "grasp_metrics": "torch_gpis.control.rollout",
    "rollout": "torch_gpis.control.rollout",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'torch_gpis' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
