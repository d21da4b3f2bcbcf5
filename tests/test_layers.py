"""The import-layer contract: core <- integrations, core <- bench <- cli, and no framework in the core.

Walks every module's imports (relative ones resolved) with ``ast``, so the rule holds for code paths the
other tests never reach. Layers, from the bottom:

    core          dvac/*.py and dvac/execution/   NumPy + array-api-compat only, at import time and lazily
    integrations  dvac/integrations/              may import the core; never bench or cli
    bench         dvac/bench/                     may import the core; never integrations or cli
    cli           dvac/cli.py                     may import anything
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = SRC / "dvac"

FRAMEWORKS = {"torch", "jax", "jaxlib", "gymnasium", "metaworld", "mujoco", "scipy", "matplotlib", "tyro",
              "ray", "safetensors", "pyarrow", "diffusers", "lerobot", "tqdm"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(source: str, module: str, is_package: bool) -> list[tuple[str, bool]]:
    """(absolute module imported, whether the import sits at module level) for every import in ``source``."""
    tree = ast.parse(source)
    package = module.split(".") if is_package else module.split(".")[:-1]
    top_level = {id(node) for node in tree.body}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, id(node) in top_level) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.append((name, id(node) in top_level))
            # "from . import analysis" imports a submodule
            found += [(f"{name}.{alias.name}", id(node) in top_level) for alias in node.names]
    return found


def _file_imports(path: Path) -> list[tuple[str, bool]]:
    return _imports(path.read_text(encoding="utf-8"), _module_name(path), path.name == "__init__.py")


def _layer(module: str) -> str:
    """The layer of a dvac module ("external" for anything else); a name like dvac.DVAC is the core."""
    parts = module.split(".")
    if parts[0] != "dvac":
        return "external"
    return parts[1] if len(parts) > 1 and parts[1] in ("integrations", "bench", "cli") else "core"


ALLOWED = {
    "core": {"core"},
    "integrations": {"core", "integrations"},
    "bench": {"core", "bench"},
    "cli": {"core", "integrations", "bench", "cli"},
}

MODULES = sorted(p for p in PACKAGE.rglob("*.py"))


def test_the_walk_sees_every_layer():
    layers = {_layer(_module_name(p)) for p in MODULES}
    assert layers == {"core", "integrations", "bench", "cli"}


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(SRC)))
def test_layering(path):
    me = _layer(_module_name(path))
    for target, _at_top in _file_imports(path):
        layer = _layer(target)
        if layer == "external":
            root = target.split(".")[0]
            if me == "core":
                assert root not in FRAMEWORKS, f"{path.name}: the core imports the framework {target!r}"
            continue
        # Existing submodule attributes ("from dvac import DVAC") resolve to dvac itself: the core.
        assert layer in ALLOWED[me], f"{path.relative_to(SRC)} ({me}) imports {target} ({layer})"


def test_contract_catches_a_violation():
    """The walk itself: a core module importing the benchmark or torch lazily, inside a function, is found."""
    imports = _imports("def f():\n    from .bench import pipeline\n    import torch\n", "dvac.maths", False)
    assert ("dvac.bench", False) in imports and ("dvac.bench.pipeline", False) in imports
    assert ("torch", False) in imports
    assert _layer("dvac.bench.pipeline") == "bench" and _layer("dvac.maths") == "core"
    assert "bench" not in ALLOWED["core"] and "bench" not in ALLOWED["integrations"]


def _import_graph() -> dict[str, set[str]]:
    """dvac module -> the dvac modules it imports, lazily or not (a lazy import still ties the two)."""
    modules = {_module_name(p): p for p in MODULES}
    return {name: {t for t, _ in _file_imports(path) if t in modules and t != name}
            for name, path in modules.items()}


def _cycle_through(module: str, graph: dict[str, set[str]]) -> list[str] | None:
    """An import path from ``module`` back to itself, or None."""
    parents: dict[str, str] = {}
    todo = [module]
    while todo:
        here = todo.pop()
        for target in sorted(graph[here]):
            if target == module:
                path = [here]
                while path[-1] != module:
                    path.append(parents[path[-1]])
                return [module, *reversed(path[:-1]), module]
            if target not in parents:
                parents[target] = here
                todo.append(target)
    return None


@pytest.mark.parametrize("module", ["dvac.bench.runner", "dvac.bench.ray_runner", "dvac.bench.processes"])
def test_the_runners_import_no_circle(module):
    """make_runner knows both runners; the Ray runner and the process plumbing below it never import it back."""
    cycle = _cycle_through(module, _import_graph())
    assert cycle is None, " -> ".join(cycle)


def test_the_circle_check_finds_a_lazy_circle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycle_through("a", graph) == ["a", "b", "c", "a"] and _cycle_through("d", graph) is None
