"""The GP core: kernels, the GPIS posterior, linear algebra, fitting, prior means, estimation."""

from torch_gpis.gp.constraints import Interval, Positive
from torch_gpis.gp.estimator import EstimatorConfig, ShapeFit, estimate_shape, fit_shape
from torch_gpis.gp.fit import FitConfig, FitResult, fit_hyperparameters
from torch_gpis.gp.gpis import GPIS, Posterior
from torch_gpis.gp.kernels import (
    Matern52,
    SquaredExponential,
    StationaryKernel,
    TwoScaleMatern52,
    TwoScaleSquaredExponential,
)
from torch_gpis.gp.local import LocalGPIS, LocalPosterior
from torch_gpis.gp.prior_mean import EllipsoidMean, fit_ellipsoid

__all__ = [
    "GPIS",
    "EllipsoidMean",
    "EstimatorConfig",
    "FitConfig",
    "FitResult",
    "LocalGPIS",
    "LocalPosterior",
    "Interval",
    "Matern52",
    "Positive",
    "Posterior",
    "ShapeFit",
    "SquaredExponential",
    "TwoScaleMatern52",
    "TwoScaleSquaredExponential",
    "StationaryKernel",
    "estimate_shape",
    "fit_ellipsoid",
    "fit_hyperparameters",
    "fit_shape",
]
