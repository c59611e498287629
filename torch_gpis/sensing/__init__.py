"""Sensing: observation models (stereo, laser, touch) and their fusion into GP observations."""

from torch_gpis.sensing.fusion import fuse, stack
from torch_gpis.sensing.laser import laser
from torch_gpis.sensing.observations import Observations, input_noise_variance
from torch_gpis.sensing.stereo import StereoCamera, stereo
from torch_gpis.sensing.tactile import tactile

__all__ = [
    "Observations",
    "StereoCamera",
    "fuse",
    "input_noise_variance",
    "laser",
    "stack",
    "stereo",
    "tactile",
]
