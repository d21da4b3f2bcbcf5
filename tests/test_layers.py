"""The import-layer contract: core <- integrations, core <- bench <- cli, and no framework in the core.

Walks every module's imports (relative ones resolved) with ``ast``, so the rule holds for code paths the
other tests never reach. Layers, from the bottom:

    core          dvac/*.py and dvac/execution/   NumPy + array-api-compat only, at import time and lazily
    integrations  dvac/integrations/              may import the core; never bench or cli
    bench         dvac/bench/                     may import the core; never integrations or cli
    cli           dvac/cli.py                     may import anything

Within the layers, no two dvac modules may import each other, directly or round a longer loop, whether the
import runs at module level, inside a function or under ``TYPE_CHECKING``: the lower module must not know
the higher one.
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


def _import_graph(sources: dict[str, tuple[str, bool]]) -> dict[str, set[str]]:
    """``{module: dvac modules it imports}`` from ``{module: (source, is_package)}``.

    An imported name resolves to the longest module of ``sources`` it starts with, so ``from dvac.bench.envs
    import EnvConfig`` is an edge to ``dvac.bench.envs``; imports of a module by itself are dropped.
    """

    def resolve(name: str) -> str | None:
        parts = name.split(".")
        while parts:
            if ".".join(parts) in sources:
                return ".".join(parts)
            parts.pop()
        return None

    graph = {}
    for module, (source, is_package) in sources.items():
        targets = {resolve(name) for name, _at_top in _imports(source, module, is_package)}
        graph[module] = {t for t in targets if t is not None and t != module}
    return graph


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import circles of ``graph``: its strongly connected components of two or more modules, sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(node: str) -> None:  # Tarjan's algorithm; the package is shallow enough for recursion
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in sorted(graph[node]):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(found)


def _package_graph() -> dict[str, set[str]]:
    return _import_graph({_module_name(p): (p.read_text(encoding="utf-8"), p.name == "__init__.py") for p in MODULES})


# Circles that are being broken on other branches. Each entry must still be a circle (a stale one fails
# test_pending_circles_still_exist), so the list empties as those changes land.
PENDING_CIRCLES = [
]


def test_no_import_circles():
    graph = _package_graph()
    circles = [c for c in _circles(graph) if c not in PENDING_CIRCLES]
    described = [" <-> ".join(c) + ": " + ", ".join(f"{a} -> {b}" for a in c for b in sorted(graph[a]) if b in c)
                 for c in circles]
    assert not described, "import circles among dvac modules:\n" + "\n".join(described)


def test_pending_circles_still_exist():
    assert [c for c in PENDING_CIRCLES if c not in _circles(_package_graph())] == []


def test_circle_check_catches_lazy_and_type_checking_imports():
    """A loop closed by an import inside a function, or under TYPE_CHECKING, is a circle; a one-way chain is not."""
    sources = {
        "dvac.low": ("def f():\n    from dvac.high import g\n", False),
        "dvac.high": ("from dvac.low import f\n", False),
        "dvac.a": ("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .c import C\n", False),
        "dvac.b": ("from dvac.a import A\n", False),
        "dvac.c": ("from dvac.b import B\n", False),
        "dvac.chain": ("from dvac.low import f\nfrom dvac import a\n", False),
    }
    graph = _import_graph(sources)
    assert graph["dvac.chain"] == {"dvac.low", "dvac.a"}
    assert _circles(graph) == [["dvac.a", "dvac.b", "dvac.c"], ["dvac.high", "dvac.low"]]
