"""torch_gpis: Gaussian process implicit surfaces for shape estimation and grasping."""

from torch_gpis.errors import (
    DeviceDtypeError,
    GPISError,
    InputDataError,
    NotPSDError,
    NumericalWarning,
    ShapeError,
)
from torch_gpis.potential import Potential

__all__ = [
    "DeviceDtypeError",
    "GPISError",
    "InputDataError",
    "NotPSDError",
    "NumericalWarning",
    "Potential",
    "ShapeError",
]
__version__ = "0.1.0"
