"""The node package's imports (read with ast: every import, also those inside functions and
under ``if TYPE_CHECKING:``) are those its docstring allows (bms_node/__init__.py): numpy,
python-can, the protocol layer ``dbc``, the standard library and itself; and inside it, each
module imports only its own layer and those below (:data:`LAYERS`), so it has no cycle."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "bms_node"

#: What bms_node may import besides the standard library (top-level names).
ALLOWED = {"bms_node", "numpy", "can", "dbc"}

#: bms_node's modules, bottom first: the math, the batch (one kernel call for many steps) and
#: the lone node's scalar step, the node, what runs nodes. ``bms_node`` (the package) and ``bms_node.errors`` (a deprecated alias
#: of dbc.errors) import no module of it.
LAYERS = (
    (
        "estimators",
        "allocation",
        "graph",
        "wmsr",
        "trigger",
        "config",
        "kernel",
        "lone_code",
        "soc_estimator",
    ),
    ("batch", "lone"),
    ("node",),
    ("group", "agent", "realtime_agent", "sync_watch"),
)


def _imports(path: Path) -> set[str]:
    """Every module name ``path`` imports (absolute; bms_node has no relative imports)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path.name}: relative import"
            if node.module == "__future__":
                continue
            names.add(node.module or "")
            # ``from bms_node import kernel`` imports the module bms_node.kernel
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def _graph() -> dict[str, set[str]]:
    modules = {p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__"}
    return {
        name: {
            m.split(".")[1]
            for m in _imports(PACKAGE / f"{name}.py")
            if m.startswith("bms_node.") and m.split(".")[1] in modules
        }
        for name in modules
    }


def test_the_node_imports_only_numpy_python_can_and_the_protocol_layer():
    wrong = sorted(
        (path.name, top)
        for path in PACKAGE.glob("*.py")
        for top in {m.split(".")[0] for m in _imports(path)}
        if top not in ALLOWED and top not in sys.stdlib_module_names
    )
    assert wrong == []


def test_every_module_has_a_layer():
    ranked = {m for layer in LAYERS for m in layer}
    assert set(_graph()) - ranked == {"errors"}


def test_the_modules_import_their_layer_and_below_only():
    rank = {m: i for i, layer in enumerate(LAYERS) for m in layer}
    graph = _graph()
    assert graph["errors"] == set()
    upward = sorted(
        (mod, dep)
        for mod, deps in graph.items()
        if mod in rank
        for dep in deps
        if dep not in rank or rank[dep] > rank[mod]
    )
    assert upward == []
    assert graph["node"] >= {"batch", "kernel"} and graph["batch"] >= {"kernel"}  # edges seen


def test_no_import_cycle_in_the_node_package():
    graph = _graph()
    done: set[str] = set()

    def visit(mod: str, path: tuple[str, ...]) -> None:
        assert mod not in path, " -> ".join((*path, mod))
        if mod in done:
            return
        for dep in sorted(graph[mod]):
            visit(dep, (*path, mod))
        done.add(mod)

    for mod in sorted(graph):
        visit(mod, ())


def test_an_import_for_type_checkers_counts(tmp_path):
    path = tmp_path / "m.py"
    path.write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from bms_node.node import BmsNode\n"
    )
    assert "bms_node.node" in _imports(path)
