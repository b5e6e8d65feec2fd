"""The package's import graph (read with ast: every import, also those inside functions and
under ``if TYPE_CHECKING:``) has no cycle, the packages import downwards only (:data:`PACKAGE_ORDER`),
and so do bus_sim's folders (:data:`LAYERS`)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("bus_sim", "bms_node", "hil_scenarios", "dbc")
#: The product's packages, bottom first: each imports only itself and those before it. ``dbc``
#: is the bus contract (protocol layer and the exception hierarchy), ``bms_node`` the node
#: logic, ``hil_scenarios`` the scenario model and its schema, ``bus_sim`` the simulator.
PACKAGE_ORDER = ("dbc", "bms_node", "hil_scenarios", "bus_sim")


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
        for node in ast.walk(tree):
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


#: The layers of bus_sim, bottom first: its folders (and the helper modules at its top). A module
#: imports only its own package and the layers below its own, never a sibling of its layer.
LAYERS = (
    ("bus_sim.busload", "bus_sim.optional", "bus_sim.outpath", "bus_sim.progress"),
    ("bus_sim.mcaplog", "bus_sim.simbus", "bus_sim.zmqbus"),
    ("bus_sim.plant", "bus_sim.faults", "bus_sim.tools", "bus_sim.simnet"),
    ("bus_sim.logs", "bus_sim.mcap_can"),
    ("bus_sim.reference",),
    ("bus_sim.core",),
    ("bus_sim.runners", "bus_sim.analysis"),
    ("bus_sim.report", "bus_sim.live", "bus_sim.conformance"),
    ("bus_sim.campaign", "bus_sim.bench"),
    ("bus_sim.cli",),
)


def _layer(module: str) -> tuple[int, str] | None:
    for rank, packages in enumerate(LAYERS):
        for pkg in packages:
            if module == pkg or module.startswith(pkg + "."):
                return rank, pkg
    return None


def test_every_module_of_bus_sim_has_a_layer():
    graph = import_graph()
    loose = [m for m in graph if m.startswith("bus_sim.") and _layer(m) is None]
    assert loose == ["bus_sim.__main__"]


def test_layers_import_downwards_only():
    graph = import_graph()
    wrong = []
    for mod, deps in graph.items():
        here = _layer(mod)
        for dep in deps:
            there = _layer(dep)
            if here is None or there is None:
                continue
            if there[0] > here[0] or (there[0] == here[0] and there[1] != here[1]):
                wrong.append((mod, dep))
    assert wrong == []


def upward_package_imports(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    rank = {pkg: i for i, pkg in enumerate(PACKAGE_ORDER)}
    return sorted(
        (mod, dep)
        for mod, deps in graph.items()
        for dep in deps
        if rank[dep.split(".")[0]] > rank[mod.split(".")[0]]
    )


def test_the_packages_import_downwards_only():
    """The protocol layer knows no node, the node no scenario model, the scenario model no
    simulator."""
    assert upward_package_imports(import_graph()) == []


def test_an_upward_import_is_found():
    graph = {"dbc.codec": {"bms_node.node"}, "bms_node.node": {"dbc.codec"}}
    assert upward_package_imports(graph) == [("dbc.codec", "bms_node.node")]


def test_the_bus_interfaces_import_only_the_protocol_layer():
    """The simulated bus and the ZeroMQ bus are python-can interfaces: their own package, the
    protocol layer ``dbc`` and the helpers at bus_sim's top (bus load arithmetic) only."""
    graph = import_graph()
    wrong = [
        (mod, dep)
        for mod, deps in graph.items()
        for iface in ("bus_sim.simbus", "bus_sim.zmqbus")
        if mod == iface or mod.startswith(iface + ".")
        for dep in deps
        if not (dep.startswith(iface) or dep.split(".")[0] == "dbc" or dep in LAYERS[0])
    ]
    assert wrong == []
    # the simulated bus across processes: those two interfaces below it, nothing else
    wrong = [
        (mod, dep)
        for mod, deps in graph.items()
        if mod.startswith("bus_sim.simnet")
        for dep in deps
        if not (
            dep.startswith(("bus_sim.simnet", "bus_sim.simbus", "bus_sim.zmqbus"))
            or dep.split(".")[0] == "dbc"
            or dep in LAYERS[0]
        )
    ]
    assert wrong == []


def test_the_core_imports_no_analysis_or_reference():
    graph = import_graph()
    wrong = [
        (mod, dep)
        for mod, deps in graph.items()
        if mod.startswith("bus_sim.core")
        for dep in deps
        if dep.startswith(("bus_sim.analysis", "bus_sim.reference", "bus_sim.report"))
    ]
    assert wrong == []


def test_at_most_six_modules_at_the_top_of_bus_sim():
    top = [
        p.name
        for p in (ROOT / "bus_sim").glob("*.py")
        if p.name not in ("__init__.py", "__main__.py")
    ]
    assert len(top) <= 6, sorted(top)
