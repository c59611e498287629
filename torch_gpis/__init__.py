"""torch_gpis: Gaussian process implicit surfaces for shape estimation and grasping."""

from torch_gpis.errors import (
    DeviceDtypeError,
    GPISError,
    InputDataError,
    NotPSDError,
    NumericalWarning,
    ShapeError,
)
from torch_gpis.gp.estimator import fit_shape
from torch_gpis.gp.fit import FitResult, fit_hyperparameters
from torch_gpis.gp.gpis import GPIS, Posterior
from torch_gpis.gp.kernels import Matern52, SquaredExponential, StationaryKernel
from torch_gpis.potential import Potential

__all__ = [
    "GPIS",
    "DeviceDtypeError",
    "FitResult",
    "Matern52",
    "Posterior",
    "SquaredExponential",
    "StationaryKernel",
    "fit_hyperparameters",
    "fit_shape",
    "GPISError",
    "InputDataError",
    "NotPSDError",
    "NumericalWarning",
    "Potential",
    "ShapeError",
]
__version__ = "0.1.0"
