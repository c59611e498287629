"""The GP core: kernels, the GPIS posterior, linear algebra, fitting, prior means, estimation."""

from torch_gpis.gp.estimator import fit_shape
from torch_gpis.gp.fit import FitResult, fit_hyperparameters
from torch_gpis.gp.gpis import GPIS, Posterior
from torch_gpis.gp.kernels import Matern52, SquaredExponential, StationaryKernel
from torch_gpis.gp.local import LocalGPIS, LocalPosterior
from torch_gpis.gp.prior_mean import EllipsoidMean, fit_ellipsoid

__all__ = [
    "GPIS",
    "EllipsoidMean",
    "FitResult",
    "LocalGPIS",
    "LocalPosterior",
    "Matern52",
    "Posterior",
    "SquaredExponential",
    "StationaryKernel",
    "fit_ellipsoid",
    "fit_hyperparameters",
    "fit_shape",
]
