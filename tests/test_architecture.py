"""The package's import structure: the layering of docs/architecture.md and no import cycles.

Read from the source with ``ast`` (no imports run), so a violation is found even in a module that no test
imports, and function-local imports count as much as top-level ones.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE_ROOT = Path(__file__).resolve().parent.parent / "trellis2"

# docs/architecture.md: a module may import only from its own layer or lower ones.
LAYERS = {
    "registry": 0, "cli": 0,
    "ovoxel": 1, "sparse": 1, "render": 1, "metrics": 1,
    "models": 2, "flow": 2,
    "data": 3, "systems": 3, "callbacks": 3,
    "train": 4, "pipelines": 4, "generate": 4, "app": 4,
    "recipes": 5,
}
# Edges inside a layer, all one way (documented there): metrics → render → ovoxel, metrics → ovoxel;
# callbacks → data; generate → pipelines; app → pipelines.
SAME_LAYER_EDGES = {("metrics", "render"), ("metrics", "ovoxel"), ("render", "ovoxel"),
                    ("callbacks", "data"), ("generate", "pipelines"), ("app", "pipelines")}
# The inference side (the pipelines, their CLI and web demo) runs without the training stack.
INFERENCE_PACKAGES = ("pipelines", "generate", "app")
TRAINING_PACKAGES = ("train", "systems", "data", "callbacks", "recipes")
TRAINING_LIBRARIES = ("lightning", "pytorch_lightning")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE_ROOT.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _all_modules():
    return sorted(p for p in PACKAGE_ROOT.rglob("*.py") if "conf" not in p.relative_to(PACKAGE_ROOT).parts)


MODULES = frozenset(_module_name(p) for p in _all_modules())


def _all_imports(path: Path, modules: frozenset[str] = MODULES, source: str | None = None) -> list[tuple[str, int, bool]]:
    """``(imported module, line, top_level)`` for every import in ``path`` (or in ``source``, read as that file),
    of any package. Relative imports are made absolute, and ``from package import name`` (``from . import
    name`` too) names the submodule ``package.name`` when that is one of ``modules``, else ``package``."""
    module = _module_name(path)
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    tree = ast.parse(path.read_text() if source is None else source, filename=str(path))
    local = {id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
             for n in ast.walk(f)}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            targets = [f"{target}.{alias.name}" if f"{target}.{alias.name}" in modules else target
                       for alias in node.names]
        elif isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        else:
            continue
        for target in dict.fromkeys(targets):
            found.append((target, node.lineno, id(node) not in local))
    return found


def _imports(path: Path) -> list[tuple[str, int, bool]]:
    """``(imported trellis2 module, line, top_level)`` for every import of the package in ``path``."""
    return [(t, line, top) for t, line, top in _all_imports(path) if t == "trellis2" or t.startswith("trellis2.")]


def _top_package(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_every_subpackage_has_a_layer():
    unknown = {_top_package(_module_name(p)) for p in _all_modules()} - set(LAYERS) - {""}
    assert not unknown, f"subpackages missing from the layer table (docs/architecture.md): {sorted(unknown)}"


def test_lower_layers_never_import_upper_ones():
    violations = []
    for path in _all_modules():
        src = _top_package(_module_name(path))
        if not src:
            continue
        for target, line, _ in _imports(path):
            dst = _top_package(target)
            if not dst or dst == src:
                continue
            if LAYERS[dst] > LAYERS[src] or (LAYERS[dst] == LAYERS[src] and (src, dst) not in SAME_LAYER_EDGES):
                violations.append(f"{path.relative_to(PACKAGE_ROOT.parent)}:{line}: {src} (layer {LAYERS[src]}) "
                                  f"imports {target} (layer {LAYERS[dst]})")
    assert not violations, "layering violations:\n" + "\n".join(violations)


def _resolve(target: str, modules: set[str]) -> str:
    # ``from trellis2.x import y`` names module trellis2.x.y when that is a module, else an object of trellis2.x
    while target not in modules and "." in target:
        target = target.rsplit(".", 1)[0]
    return target


def _find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan)."""
    index, low, on_stack, stack, cycles, counter = {}, {}, set(), [], [], [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for m in sorted(graph):
        if m not in index:
            visit(m)
    return cycles


def test_no_import_cycles_between_modules():
    paths = {_module_name(p): p for p in _all_modules()}
    modules = set(paths)
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for module, path in paths.items():
        for target, _, _ in _imports(path):
            dst = _resolve(target, modules)
            # a package's __init__ re-exporting its own submodules is not a cycle of concepts
            if dst != module and not dst.startswith(module + ".") and not module.startswith(dst + "."):
                graph[module].add(dst)
    cycles = _find_cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join(" ⇄ ".join(c) for c in cycles)


def _reached_from(roots: list[str], graph: dict[str, set[str]]) -> dict[str, str]:
    """Every module that importing ``roots`` loads (importing ``a.b.c`` runs ``a`` and ``a.b`` too), each with
    the module that imports it first (breadth first)."""
    parent: dict[str, str] = {root: "" for root in roots}
    todo = list(roots)
    while todo:
        module = todo.pop(0)
        parts = module.split(".")
        packages = {".".join(parts[:i]) for i in range(1, len(parts))} & set(graph)
        for dst in sorted(graph[module] | packages):
            if dst not in parent:
                parent[dst] = module
                todo.append(dst)
    return parent


def _chain(module: str, parent: dict[str, str]) -> str:
    chain = [module]
    while parent[chain[-1]]:
        chain.append(parent[chain[-1]])
    return " ← ".join(chain)


def test_the_inference_side_loads_no_training_module_and_no_lightning():
    """pipelines, generate and app import (directly or through any module they import) no module of the
    training stack and not Lightning: generating needs none of it."""
    paths = {_module_name(p): p for p in _all_modules()}
    graph = {m: {_resolve(t, MODULES) for t, _, _ in _imports(path)} - {m} for m, path in paths.items()}
    roots = sorted(m for m in paths if _top_package(m) in INFERENCE_PACKAGES)
    assert roots
    parent = _reached_from(roots, graph)
    training = sorted(m for m in parent if _top_package(m) in TRAINING_PACKAGES)
    assert not training, "the inference side imports training modules:\n" + "\n".join(_chain(m, parent) for m in training)
    lightning = sorted(f"{t} ← {_chain(m, parent)}" for m in parent for t, _, _ in _all_imports(paths[m])
                       if t.split(".")[0] in TRAINING_LIBRARIES)
    assert not lightning, "the inference side imports Lightning:\n" + "\n".join(lightning)


def test_the_cycle_finder_finds_cycles():
    assert _find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _find_cycles({"a": {"b"}, "b": set()}) == []


def test_the_checker_sees_function_local_and_relative_imports():
    # the checker itself: a relative import inside a function is resolved and marked local
    path = PACKAGE_ROOT / "metrics" / "base.py"
    found = _imports(path)
    assert all(top for _, _, top in found)
    probe = PACKAGE_ROOT / "metrics" / "modules.py"
    names = {t for t, _, _ in _imports(probe)}
    assert "trellis2.metrics.base" in names and "trellis2.registry" in names


def test_the_checker_resolves_imported_submodules():
    # `from package import name` is an edge to the submodule package.name when that is a module
    source = ("from . import format as fmt\nfrom .. import sparse\nfrom trellis2 import ovoxel, registry\n"
              "from trellis2.data import synthetic_nope, stream\nfrom .shards import ShardWriter\nimport lightning.pytorch\n")
    found = [t for t, _, _ in _all_imports(PACKAGE_ROOT / "data" / "probe.py", source=source)]
    assert found == ["trellis2.data.format", "trellis2.sparse", "trellis2.ovoxel", "trellis2.registry",
                     "trellis2.data", "trellis2.data.stream", "trellis2.data.shards", "lightning.pytorch"]


if __name__ == "__main__":  # pragma: no cover
    pytest.main([__file__, "-q"])
