"""The package's import graph (read with ast, every import, also those inside functions) has no
cycle, and the layers import downwards only: core below runners below the command line."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("bus_sim", "bms_node", "hil_scenarios", "dbc")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def import_graph() -> dict[str, set[str]]:
    """module -> the package modules it imports (anywhere in its text)."""
    files = {
        _module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py") if p.is_file()
    }
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        deps: set[str] = set()
        tree = ast.parse(path.read_text(), str(path))
        typing_only = {
            id(inner)
            for block in ast.walk(tree)
            if isinstance(block, ast.If) and "TYPE_CHECKING" in ast.unparse(block.test)
            for stmt in block.body
            for inner in ast.walk(stmt)
        }  # imports for type checkers only: not executed, no runtime dependency
        for node in ast.walk(tree):
            if id(node) in typing_only:
                continue
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                submodules = [f"{base}.{a.name}" for a in node.names]
                # ``from pkg import module`` depends on the module (and the package only
                # through its own __init__, which runs first anyway)
                targets = [s for s in submodules if s in files] or [base]
            for t in targets:
                if t in files and t != name:
                    deps.add(t)
        graph[name] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycle():
    graph = import_graph()
    assert "bus_sim.core.engine" in graph and graph["bus_sim.cli.run_cmd"]
    assert cycles(graph) == []


def test_layers_import_downwards_only():
    graph = import_graph()
    rules = {
        "bus_sim.core": ("bus_sim.runners", "bus_sim.cli"),
        "bus_sim.runners": ("bus_sim.cli", "bus_sim.campaign"),
        "bus_sim.campaign": ("bus_sim.cli",),
        "bms_node": ("bus_sim.runners", "bus_sim.cli"),
    }
    wrong = [
        (mod, dep)
        for mod, deps in graph.items()
        for layer, above in rules.items()
        if mod == layer or mod.startswith(layer + ".")
        for dep in deps
        if any(dep == a or dep.startswith(a + ".") for a in above)
    ]
    assert wrong == []
