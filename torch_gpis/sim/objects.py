"""Object names, as ``torch-gpis grasp --object`` and ``evaluate --objects`` take them.

One comma-separated string names one or more objects; each item is

* a primitive: ``box``, ``cylinder``, ``ball`` (the paper's objects, :data:`PRIMITIVES`), or
  ``paper`` for all three;
* an object file (``.urdf``, ``.obj``, ``.stl``), as a path or relative to ``pybullet_data``
  (``duck_vhacd.urdf``);
* a folder (local or inside ``pybullet_data``): its URDFs, or if it has none its meshes, or
  if it has neither the URDFs in its subfolders, sorted (``random_urdfs``: all 1000);
* a numbered range ``FOLDER:A-B`` such as ``random_urdfs:000-299``: for each number ``NNN``
  (zero-padded to the width of ``A``) the file ``FOLDER/NNN/NNN.urdf`` or ``FOLDER/NNN.urdf``.

Names inside ``pybullet_data`` stay relative (``random_urdfs/000/000.urdf``), so an episode's
id does not depend on where PyBullet is installed; :class:`~torch_gpis.sim.scene.ObjectSpec`
looks them up the same way.
"""

from __future__ import annotations

import re
from pathlib import Path

import pybullet_data

from torch_gpis.errors import InputDataError

#: The paper's parametric objects.
PRIMITIVES = ("box", "cylinder", "ball")
#: Object file types the scene can load.
OBJECT_SUFFIXES = (".urdf", ".obj", ".stl")
_RANGE = re.compile(r"^(?P<folder>.+):(?P<a>\d+)-(?P<b>\d+)$")


def _data() -> Path:
    return Path(pybullet_data.getDataPath())


def _folder(name: str) -> tuple[Path, str] | None:
    """The folder and the prefix its files' names get (``""`` local, relative in pybullet_data)."""
    if Path(name).is_dir():
        return Path(name), str(Path(name))
    if (_data() / name).is_dir():
        return _data() / name, name
    return None


def _join(prefix: str, rel: str) -> str:
    return str(Path(prefix) / rel)


def _file(name: str) -> str | None:
    if Path(name).suffix.lower() not in OBJECT_SUFFIXES:
        return None
    if Path(name).is_file() or (_data() / name).is_file():
        return name
    return None


def _folder_files(root: Path) -> list[str]:
    """A folder's objects, relative to it and sorted.

    Its URDFs (which name their own meshes), else its meshes, else the URDFs one level down
    (``NNN/NNN.urdf``).
    """
    top = sorted(p for p in root.iterdir() if p.is_file())
    urdf = [p.name for p in top if p.suffix.lower() == ".urdf"]
    if urdf:
        return urdf
    meshes = [p.name for p in top if p.suffix.lower() in OBJECT_SUFFIXES]
    if meshes:
        return meshes
    return sorted(str(p.relative_to(root)) for p in root.glob("*/*.urdf"))


def _range(folder: str, a: str, b: str) -> list[str]:
    found = _folder(folder)
    if found is None:
        raise InputDataError(f"no folder {folder!r} (locally or in pybullet_data)")
    root, prefix = found
    lo, hi, width = int(a), int(b), len(a)
    if hi < lo:
        raise InputDataError(f"range {a}-{b} is empty")
    out = []
    for i in range(lo, hi + 1):
        n = f"{i:0{width}d}"
        for rel in (f"{n}/{n}.urdf", f"{n}.urdf"):
            if (root / rel).is_file():
                out.append(_join(prefix, rel))
                break
        else:
            raise InputDataError(f"{folder}:{a}-{b}: no {n}/{n}.urdf or {n}.urdf in {root}")
    return out


def resolve_object(item: str) -> list[str]:
    """The object names one item stands for (see the module notes); raises on unknown names."""
    item = item.strip()
    if item in PRIMITIVES:
        return [item]
    if item == "paper":
        return list(PRIMITIVES)
    m = _RANGE.match(item)
    if m and not Path(item).exists():
        return _range(m["folder"], m["a"], m["b"])
    f = _file(item)
    if f is not None:
        return [f]
    found = _folder(item)
    if found is not None:
        root, prefix = found
        files = _folder_files(root)
        if not files:
            raise InputDataError(f"folder {item!r} holds no {'/'.join(OBJECT_SUFFIXES)} file")
        return [_join(prefix, f) for f in files]
    raise InputDataError(
        f"{item!r} is neither one of {', '.join(PRIMITIVES)}, paper, an existing "
        f"{'/'.join(OBJECT_SUFFIXES)} file (locally or in pybullet_data), a folder nor a "
        "range FOLDER:A-B"
    )


def resolve_objects(spec: str) -> list[str]:
    """All object names of a comma-separated list, in order.

    Args:
        spec: E.g. ``"box,duck_vhacd.urdf,random_urdfs:000-009"``.

    Returns:
        Names that :class:`~torch_gpis.sim.scene.ObjectSpec` accepts as ``kind``.

    Raises:
        InputDataError: An item names no object, or the list is empty.
    """
    out: list[str] = []
    for item in spec.split(","):
        if item.strip():
            out += resolve_object(item)
    if not out:
        raise InputDataError("the object list names no object")
    return out
