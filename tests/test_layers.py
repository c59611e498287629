"""The package's layers (docs/conventions.md): no upward imports, no cycles, heavy extras on top.

Every module of ``torch_gpis`` is parsed (not imported) and each of its imports, lazy ones
inside functions included, is resolved to the module it loads.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "torch_gpis"
#: Lowest first; a module may import its own layer and the ones below.
LAYERS = [
    {"errors", "_validation", "_optional", "_masks", "potential"},
    {"sensing"},
    {"gp"},
    {"shapes"},
    {"geometry"},
    {"control"},
    {"sim"},
    {"evaluation"},
    {"experiments"},
    {"cli"},
]
#: Only these layers may import the simulator, the cluster and the plotting library directly
#: (everywhere else they go through ``torch_gpis._optional.require``).
HEAVY = {"pybullet", "pybullet_data", "ray", "matplotlib"}
HEAVY_OK = {"sim", "evaluation", "experiments"}
#: Cycles that exist and are to be removed (this list may only shrink): ``geometry.grid.inside``
#: lazily calls ``geometry.mesh.mesh_contains`` for a trimesh, and ``mesh`` builds on ``grid``.
KNOWN_CYCLES: set[frozenset[str]] = set()


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES = {module_name(p): p for p in PACKAGE.rglob("*.py")}


def layer(module: str) -> int | None:
    """The layer index of a module; None for the package's facade ``torch_gpis/__init__``."""
    if module == "torch_gpis":
        return None
    stage = module.split(".")[1]
    for i, names in enumerate(LAYERS):
        if stage in names:
            return i
    raise AssertionError(f"{module} belongs to no layer: add it to LAYERS and docs")


def imports(module: str) -> set[str]:
    """Modules (ours, resolved to a file) and third-party top-level names ``module`` imports."""
    path = MODULES[module]
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            for a in node.names:  # `from pkg import mod` loads pkg.mod when it is a module
                sub = f"{base}.{a.name}"
                out.add(sub if sub in MODULES else base)
    resolved = set()
    for name in out:
        if name.split(".")[0] != "torch_gpis":
            resolved.add(name.split(".")[0])
            continue
        while name not in MODULES:  # `import torch_gpis.gp.kernels.X`: the longest module
            name = name.rsplit(".", 1)[0]
        resolved.add(name)
    return resolved


GRAPH = {m: {i for i in imports(m) if i in MODULES} for m in MODULES}


def test_every_module_has_a_layer():
    for m in MODULES:
        layer(m)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_upward_imports(module):
    mine = layer(module)
    if mine is None:
        return  # the facade re-exports every stage
    upward = sorted(i for i in GRAPH[module] if layer(i) is None or layer(i) > mine)
    assert not upward, f"{module} (layer {mine}) imports higher layers: {upward}"


def find_cycles(graph: dict[str, set[str]]) -> set[frozenset[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, cycles = {}, {}, [], set(), set()

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.add(frozenset(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def test_find_cycles_on_a_known_graph():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"e2"}, "e2": {"e"}, "f": set()}
    assert find_cycles(g) == {frozenset("abc"), frozenset({"e", "e2"})}
    assert find_cycles({"a": {"b"}, "b": set()}) == set()


def test_no_import_cycles():
    # the facade is left out: importing any submodule runs it first, which does not make it a
    # dependency of that submodule
    graph = {m: GRAPH[m] - {"torch_gpis"} for m in MODULES if m != "torch_gpis"}
    found = find_cycles(graph)
    assert found <= KNOWN_CYCLES, f"new import cycles: {sorted(map(sorted, found - KNOWN_CYCLES))}"
    assert found == KNOWN_CYCLES, "a known cycle is gone: drop it from KNOWN_CYCLES"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_heavy_extras_only_on_top(module):
    if layer(module) is None:
        heavy = imports(module) & HEAVY
    elif module.split(".")[1] in HEAVY_OK:
        return
    else:
        heavy = imports(module) & HEAVY
    assert not heavy, f"{module} imports {sorted(heavy)} directly (use torch_gpis._optional)"


def test_resolver_sees_lazy_and_third_party_imports():
    # mesh imports grid at the top; metrics imports mesh inside a function; scene imports pybullet
    assert "torch_gpis.geometry.grid" in imports("torch_gpis.geometry.mesh")
    assert "torch_gpis.geometry.mesh" in imports("torch_gpis.geometry.metrics")
    assert "pybullet" in imports("torch_gpis.sim.scene")
    assert (
        layer("torch_gpis.sim.scene") > layer("torch_gpis.control.robot") > layer("torch_gpis.gp")
    )
