"""PyBullet simulation: scenes, simulated stereo camera and touch, grasp-and-lift episodes.

PyBullet is an optional extra (``pip install torch_gpis[sim]``); only this subpackage and the
``grasp`` command import it.
"""

from torch_gpis._optional import require

require("pybullet", extra="sim")
