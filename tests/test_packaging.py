"""What the wheel ships and what it needs: packages, package data, declared imports, extras."""

import ast
import importlib.metadata
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from torch_gpis._optional import EXTRAS

tomllib = pytest.importorskip("tomllib")  # Python >= 3.11

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
CORE = {"torch", "numpy", "pytorch_kinematics"}


def requirement_name(req: str) -> str:
    """``'mkdocstrings[python]>=0.24'`` -> ``'mkdocstrings'`` (normalised)."""
    for sep in "[<>=!~; ":
        req = req.split(sep)[0]
    return req.lower().replace("_", "-")


def third_party_imports() -> dict[str, set[str]]:
    """Top-level modules imported anywhere in torch_gpis that are neither stdlib nor our own."""
    found: dict[str, set[str]] = {}
    for path in (ROOT / "torch_gpis").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top not in sys.stdlib_module_names and top != "torch_gpis":
                    found.setdefault(top, set()).add(str(path.relative_to(ROOT)))
    return found


def test_packages_list_matches_the_tree():
    tree = {
        ".".join(p.parent.relative_to(ROOT).parts)
        for p in (ROOT / "torch_gpis").rglob("__init__.py")
    }
    tools = PYPROJECT["tool"]["setuptools"]
    assert set(tools["packages"]) == tree | {"torch_gpis.urdf"}
    assert tools["package-dir"] == {"torch_gpis.urdf": "urdf"}
    shipped = list((ROOT / "urdf").glob(tools["package-data"]["torch_gpis.urdf"][0]))
    assert [p.name for p in shipped] == ["lwa_sdh.urdf"]


def test_robot_urdf_comes_from_the_package_resource():
    from importlib import resources

    from torch_gpis.control.robot import Robot

    ref = resources.files("torch_gpis.urdf").joinpath("lwa_sdh.urdf")
    path = Robot().urdf_path
    assert path.is_file() and path.samefile(Path(str(ref)))


def test_every_import_is_declared():
    deps = {requirement_name(r) for r in PYPROJECT["project"]["dependencies"]}
    extras = {
        k: {requirement_name(r) for r in v}
        for k, v in PYPROJECT["project"]["optional-dependencies"].items()
    }
    dists = importlib.metadata.packages_distributions()
    for module, files in third_party_imports().items():
        assert module in CORE or module in EXTRAS, f"{module} (imported in {files}) is undeclared"
        dist = {requirement_name(d) for d in dists[module]}
        if module in CORE:
            assert dist & deps, f"{module} is a core import but not a dependency"
        else:
            assert dist & extras[EXTRAS[module]], f"{module}: not in extra {EXTRAS[module]!r}"
    for module in CORE:
        assert {requirement_name(d) for d in dists[module]} & deps


def test_extras():
    extras = PYPROJECT["project"]["optional-dependencies"]
    assert {"sim", "viz", "mesh", "eval", "ray", "docs", "test", "all"} <= set(extras)
    everything = extras["all"][0]
    assert everything.startswith("torch_gpis[")
    named = set(everything[len("torch_gpis[") : -1].split(","))
    # bench (open3d, a benchmark baseline) is large and stays out of all
    assert named == set(extras) - {"all", "cli", "bench"}
    assert set(EXTRAS.values()) <= set(extras)
    assert PYPROJECT["project"]["scripts"] == {"torch-gpis": "torch_gpis.cli:main"}


BLOCKED = textwrap.dedent(
    """
    import sys
    for m in {blocked!r}:
        sys.modules[m] = None  # as if not installed
    import torch_gpis
    import torch_gpis.control, torch_gpis.geometry, torch_gpis.gp, torch_gpis.sensing
    import torch_gpis.shapes
    from torch_gpis import GPIS, SquaredExponential
    from torch_gpis.control.robot import Robot
    from torch_gpis._optional import MissingExtraError
    assert Robot().urdf_path.is_file()
    for module, extra in (("torch_gpis.sim", "sim"), ("torch_gpis.geometry.mesh", "mesh")):
        try:
            __import__(module)
        except MissingExtraError as exc:
            assert f"torch_gpis[{{extra}}]" in str(exc), str(exc)
        else:
            raise AssertionError(module + " imported without its extra")
    from torch_gpis.cli import main
    assert main(["grasp", "--out", "unused"]) == 1
    print("core ok")
    """
)


# pytorch-kinematics itself imports matplotlib (and so Pillow) and scipy: those cannot be
# missing where the core works, so only the other extras are blocked
NEEDED_BY_CORE = {"matplotlib", "PIL", "scipy"}


def test_core_imports_without_extras():
    code = BLOCKED.format(blocked=sorted(set(EXTRAS) - NEEDED_BY_CORE) + ["skimage.measure"])
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().endswith("core ok")
    assert "torch-gpis grasp: error:" in r.stderr and "pip install 'torch_gpis[sim]'" in r.stderr


@pytest.mark.parametrize(("module", "extra"), sorted(EXTRAS.items()))
def test_missing_module_names_its_extra(module, extra, monkeypatch):
    from torch_gpis._optional import MissingExtraError, pyplot, require

    monkeypatch.setitem(sys.modules, module, None)
    with pytest.raises(MissingExtraError, match=rf"pip install 'torch_gpis\[{extra}\]'"):
        require(module)
    if module == "matplotlib":
        with pytest.raises(ImportError, match=r"torch_gpis\[viz\]"):
            pyplot()


def test_docs_cover_every_module():
    # the API reference lists every public module, and the pages the docstrings cite exist
    pages = "\n".join(p.read_text() for p in (ROOT / "docs" / "api").glob("*.md"))
    listed = {line[4:].strip() for line in pages.splitlines() if line.startswith("::: ")}
    for path in (ROOT / "torch_gpis").rglob("*.py"):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        if any(p.startswith("_") for p in parts[1:]) and parts[-1] != "_optional":
            continue
        assert ".".join(parts) in listed, f"{'.'.join(parts)} is missing from docs/api/"
    nav = (ROOT / "mkdocs.yml").read_text()
    for md in (ROOT / "docs").rglob("*.md"):
        assert str(md.relative_to(ROOT / "docs")) in nav, f"{md} is not in the mkdocs nav"
    for path in (ROOT / "torch_gpis").rglob("*.py"):
        for cited in set(re.findall(r"docs/[\w/]+\.md", path.read_text())):
            assert (ROOT / cited).is_file(), f"{path} cites {cited}, which does not exist"
