"""Optional dependencies: import them by name, or fail with the extra that installs them.

The core (``gp``, ``sensing``, ``shapes``, ``geometry`` without ``geometry.mesh``, ``control``)
needs only torch, numpy and pytorch-kinematics. Everything else comes with an extra of the
``torch_gpis`` distribution (see ``docs/install.md``): ``sim`` (PyBullet), ``viz`` (matplotlib,
Pillow), ``mesh`` (scikit-image, trimesh), ``eval`` (pebble, tqdm), ``ray``.
"""

from __future__ import annotations

import importlib
from types import ModuleType

#: The extra that provides each optional top-level module.
EXTRAS: dict[str, str] = {
    "pybullet": "sim",
    "pybullet_data": "sim",
    "matplotlib": "viz",
    "PIL": "viz",
    "skimage": "mesh",
    "trimesh": "mesh",
    "scipy": "mesh",
    "pebble": "eval",
    "tqdm": "eval",
    "ray": "ray",
}


class MissingExtraError(ImportError):
    """An optional dependency is not installed; the message names the extra to install."""


def require(module: str, extra: str | None = None) -> ModuleType:
    """Import ``module`` (dotted names allowed) or raise :class:`MissingExtraError`.

    Args:
        module: Module to import, e.g. ``"pybullet"`` or ``"skimage.measure"``.
        extra: The extra that installs it; default from :data:`EXTRAS` by top-level name.

    Returns:
        The imported module.
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        top = module.split(".")[0]
        extra = extra or EXTRAS.get(top, "all")
        raise MissingExtraError(
            f"{module!r} is not installed; it comes with the {extra!r} extra: "
            f"pip install 'torch_gpis[{extra}]'"
        ) from exc


def pyplot() -> ModuleType:
    """``matplotlib.pyplot`` on the non-interactive Agg backend (files only, no display)."""
    matplotlib = require("matplotlib", extra="viz")
    matplotlib.use("Agg")
    return require("matplotlib.pyplot", extra="viz")
