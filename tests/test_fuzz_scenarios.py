"""Fuzz of scenario documents (issue 13): random TOML trees built from the real schema (the
shipped scenarios and the loader's key tables) with mutated types, values and keys, random
fault tables, and random text, through the loader and then through what a run builds before
its first tick (fault layers, nodes, loads, a few ticks of the reference runner; a handful also
run a few ticks on the simulated bus). Every case must end in a result or in one
:class:`dbc.errors.BessHilError` whose message is one line naming the file and the field,
within a time bound: never another exception, never a hang.

In CI the examples are fixed: ``derandomize`` (a seed derived from the test), a fixed number.
A longer, random run is one option away::

    BESS_HIL_FUZZ=long .venv/bin/python -m pytest -q tests/test_fuzz_scenarios.py -p no:xdist -s

(``BESS_HIL_FUZZ_EXAMPLES=N`` sets the number of examples; ``-s`` prints the outcome table:
examples accepted, and one-line errors by field.)
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import re
import signal
import sys
import tempfile
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from bus_sim.campaign.tomlw import dumps  # noqa: E402
from dbc.errors import BessHilError, ScenarioError  # noqa: E402
from hil_scenarios import loader  # noqa: E402
from hil_scenarios.faults import SENSOR_KINDS  # noqa: E402
from hil_scenarios.loader import loads_scenario  # noqa: E402

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

LONG = os.environ.get("BESS_HIL_FUZZ") == "long"
EXAMPLES = int(os.environ.get("BESS_HIL_FUZZ_EXAMPLES", 5000 if LONG else 250))
#: Wall-clock bound of one example (load + pre-run checks), s: a hang fails the test.
CASE_TIMEOUT_S = 20.0

FUZZ = settings(
    max_examples=EXAMPLES,
    derandomize=not LONG,  # CI: the same examples every run
    deadline=None,  # the bound is CASE_TIMEOUT_S (a slow machine must not flake)
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

SCENARIO_DIR = Path(loader.__file__).parent
BASES = {p.stem: p.read_text() for p in sorted(SCENARIO_DIR.glob("case*.toml"))}
BASE_TREES = {name: tomllib.loads(text) for name, text in BASES.items()}
WORKDIR = Path(tempfile.mkdtemp(prefix="bess_hil_fuzz_"))  # relative CSV paths resolve here
(WORKDIR / "load.csv").write_text("time_h,value\n0,0.05\n1,0.06\n")

#: Every key the schema knows (the loader's tables and the fault parameters).
SCHEMA_KEYS = sorted(
    {
        *loader.TOP_KEYS,
        *loader.TIMING_KEYS,
        *loader.ESTIMATOR_KEYS,
        *loader.PT_KEYS,
        *loader.FAULT_KEYS,
        *(k for keys in loader.GRAPH_KEYS_BY_KIND.values() for k in keys),
        *(k for keys in loader.NODE_KEYS_BY_UNITS.values() for k in keys),
        *(k for keys in loader.LOAD_KEYS_BY_KIND.values() for k in keys),
        "id",
        "soc0",
        "load",
        "rat",
        "probability",
        "nod",
    }
)

# ---- values and TOML text --------------------------------------------------------------------

EDGE_NUMBERS = [0, 1, -1, 2, 3, 14, 15, 127, 128, 255, 256, 1000, 10_000, 65535, 65536,
                2**32, 2**63 - 1, -(2**63), 0.0, -0.0, 0.5, 0.9999, 1.0, 1.5, 5.0, 5.48575, 65.535,
                65.536, 4e-4, 1e-300, 5e-324, 1e300, 1e308, -1e308, math.inf, -math.inf,
                math.nan]  # fmt: skip
EDGE_STRINGS = ["", "auto", "ppc", "linear", "prescribed_time", "ring", "star", "random",
                "edges", "sine", "steps", "csv", "constant", "piecewise_linear", "kwh",
                "proportional", "frame_loss", "node_loss", "delay", "babble", "spoof", "Est",
                "Cmd", "own", "valid", "FF", "zz", "load.csv", "../../x", "/tmp/x", "nan",
                "\u00e9\u00e8", "a\nb"]  # fmt: skip

scalars = st.one_of(
    st.sampled_from(EDGE_NUMBERS),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(EDGE_STRINGS),
    st.text(max_size=8),
    st.booleans(),
)
values = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.dictionaries(st.sampled_from(SCHEMA_KEYS) | st.text(max_size=6), inner, max_size=3),
    ),
    max_leaves=6,
)


def toml_document(tree: dict[str, Any]) -> str:
    """TOML text of a (mutated) scenario tree: the campaign's writer, which TOML parses back."""
    return dumps(tree)


def test_the_toml_writer_round_trips():
    for tree in BASE_TREES.values():
        assert tomllib.loads(toml_document(tree)) == tree


# ---- mutations of the real schema ------------------------------------------------------------


@st.composite
def fault_tables(draw) -> dict[str, Any]:
    """A fault table of a real kind with some of its real parameters, values random."""
    from bus_sim.faults.kinds import FAULT_PARAMS

    # the sensor kinds need a [sensors] table, which no base but case1_battery has: they are
    # refused at load on the others (tests/test_sensors_faults.py tries them)
    kind = draw(st.sampled_from([k for k in loader.FAULT_KINDS if k not in SENSOR_KINDS]))
    table: dict[str, Any] = {"kind": kind, "t_start_h": draw(st.sampled_from([0.0, 0.01, 1.0]))}
    if draw(st.booleans()):
        table["node"] = draw(st.sampled_from([1, 2, 3, 99]))
    for key in FAULT_PARAMS.get(kind, ()):
        if draw(st.booleans()):
            table[key] = draw(scalars)
    if draw(st.integers(0, 4)) == 0:
        table[draw(st.sampled_from(SCHEMA_KEYS))] = draw(scalars)
    return table


FACTORS = [-1.0, 0.0, 0.1, 0.5, 0.99, 1.01, 2.0, 10.0, 1e3, 1e6, 1e300]
ALL_OPS = ("set", "set", "delete", "add", "copy", "perturb", "perturb")


@st.composite
def mutated_trees(draw, max_mutations: int = 4, ops: tuple[str, ...] = ALL_OPS) -> dict[str, Any]:
    """A shipped scenario's tree, maybe with random fault tables, then up to ``max_mutations``
    of: a value replaced by a random one, a key deleted, a schema key (or a random one) added,
    an entry copied, a number scaled (``perturb``: the same type, a value out of its range)."""
    tree = json.loads(json.dumps(BASE_TREES[draw(st.sampled_from(sorted(BASE_TREES)))]))
    if draw(st.booleans()):
        tree.setdefault("faults", [])
        tree["faults"] += draw(st.lists(fault_tables(), min_size=1, max_size=3))
    for _ in range(draw(st.integers(0 if "faults" in tree else 1, max_mutations))):
        node: Any = tree
        while True:  # walk down to a random table or array
            children = [
                k for k, v in (node.items() if isinstance(node, dict) else enumerate(node))
                if isinstance(v, (dict, list))
            ]  # fmt: skip
            if not children or draw(st.integers(0, 2)) == 0:
                break
            node = node[draw(st.sampled_from(children))]
        op = draw(st.sampled_from(ops))
        items = list(node.items() if isinstance(node, dict) else enumerate(node))
        numeric = [k for k, v in items if isinstance(v, (int, float)) and not isinstance(v, bool)]
        if op == "perturb" and numeric:
            key = draw(st.sampled_from(numeric))
            scaled = node[key] * draw(st.sampled_from(FACTORS))
            node[key] = (
                int(scaled) if isinstance(node[key], int) and abs(scaled) < 2**63 else scaled
            )
        elif op == "perturb":
            continue
        elif isinstance(node, dict):
            keys = sorted(node)
            if op in ("set", "delete", "copy") and keys:
                key = draw(st.sampled_from(keys))
                if op == "delete":
                    del node[key]
                elif op == "set":
                    node[key] = draw(values)
                else:
                    node[draw(st.sampled_from(SCHEMA_KEYS))] = node[key]
            else:
                node[draw(st.sampled_from(SCHEMA_KEYS) | st.text(max_size=6))] = draw(values)
        elif node:
            i = draw(st.integers(0, len(node) - 1))
            if op == "delete":
                del node[i]
            elif op == "copy":
                node.append(json.loads(json.dumps(node[i])))
            else:
                node[i] = draw(values)
        else:
            node.append(draw(values))
    return tree


@st.composite
def mangled_texts(draw) -> str:
    """A shipped scenario's text with characters cut, inserted or replaced."""
    text = BASES[draw(st.sampled_from(sorted(BASES)))]
    for _ in range(draw(st.integers(1, 6))):
        i = draw(st.integers(0, len(text)))
        j = min(len(text), i + draw(st.integers(0, 8)))
        text = text[:i] + draw(st.text(max_size=4)) + text[j:]
    return text


# ---- the property ----------------------------------------------------------------------------

OUTCOMES: Counter[str] = Counter()


@contextlib.contextmanager
def time_bound(seconds: float):
    """Fail (not hang) if the block takes longer than ``seconds`` of wall time."""

    def expire(*_):
        raise TimeoutError(f"a fuzz case took longer than {seconds:g} s")

    old = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _short(scenario, ticks: int = 3):
    """The scenario cut to a few ticks (the run's objects are the same, the run short)."""
    timing = scenario.timing
    short = dataclasses.replace(timing, duration_h=min(timing.duration_h, ticks * timing.period_h))
    return dataclasses.replace(scenario, timing=short)


def prepare_run(scenario) -> None:
    """What a run builds before its first tick, and a few ticks of the reference runner."""
    import numpy as np

    from bms_node.node import BmsNode, NodeConfig
    from bus_sim.core.faultbus import NodeFaultLayer
    from bus_sim.faults.kinds import MeasLoss, SimFaults, fault_specs
    from bus_sim.plant.loads import LoadSet
    from bus_sim.reference.runner import simulate

    fault_specs(scenario)
    MeasLoss(scenario)
    SimFaults(scenario)
    for nid in scenario.node_ids:
        NodeFaultLayer(scenario, nid)
        BmsNode(NodeConfig.from_scenario(scenario, nid))
    t = np.linspace(0.0, scenario.timing.duration_h, 50)
    assert np.isfinite(LoadSet(scenario.nodes).evaluate_many(t)).all()
    plant = getattr(scenario, "plant", None)
    if (plant is not None and plant.physical) or getattr(scenario, "network", None) is not None:
        return  # the reference runner steps the ideal plant only (it refuses these in one line)
    trace = simulate(_short(scenario), "fixed")
    assert np.isfinite(trace.phat).all() and np.isfinite(trace.ehat).all()


def check_document(text: str) -> str:
    """Load ``text`` and prepare its run; returns the outcome ("accepted" or the field)."""
    source = str(WORKDIR / "fuzz.toml")
    with time_bound(CASE_TIMEOUT_S):
        try:
            scenario = loads_scenario(text, source=source, base_dir=WORKDIR, name="fuzz")
            prepare_run(scenario)
        except BessHilError as exc:
            message = str(exc)
            assert "\n" not in message and "\r" not in message, repr(message)
            assert message.strip(), type(exc)
            if isinstance(exc, ScenarioError):
                assert message.startswith(f"{source}: {exc.field}: "), message
                if re.fullmatch(r"line \d+|toml", exc.field):
                    return "error TOML syntax"
                return "error " + re.sub(r"\[\d+\]", "[i]", exc.field)
            return f"error {type(exc).__name__}"
    return "accepted"


def _tally(outcome: str, tally: Counter[str]) -> None:
    OUTCOMES[outcome] += 1
    tally[outcome] += 1
    tally["examples"] += 1


def _share(tally: Counter[str], outcome: str) -> float:
    return tally[outcome] / max(tally["examples"], 1)


def test_mutated_schema_documents():
    tally: Counter[str] = Counter()

    @FUZZ
    @given(tree=mutated_trees())
    def case(tree):
        _tally(check_document(toml_document(tree)), tally)

    case()
    errors = [k for k in tally if k.startswith("error ")]
    print(f"mutated trees: {len(errors)} kinds of error, {dict(tally.most_common(6))}")
    assert tally["examples"] >= EXAMPLES // 2, tally
    # measured with the CI seed: 22 to 25 of 250 accepted (the derandomised examples differ
    # with the tests that ran before in the same process: 10 of 250 in a CI worker while the
    # sensor fault kinds, refused on every base but one, were still drawn), the rest one-line
    # errors of 56 kinds (by field, or TOML syntax); a strategy whose documents no longer
    # reach the run (accepted: loaded and prepared, a few reference ticks) fails here
    assert _share(tally, "accepted") >= 0.03, tally
    assert len(errors) >= 20, tally


def test_mangled_scenario_text():
    tally: Counter[str] = Counter()

    @FUZZ
    @given(text=mangled_texts())
    def case(text):
        _tally(check_document(text), tally)

    case()
    print(f"mangled texts: {dict(tally.most_common(6))}")
    assert tally["examples"] >= EXAMPLES // 2, tally
    # measured with the CI seed: 25 of 250 accepted, 214 TOML syntax errors, 11 field errors
    assert _share(tally, "accepted") >= 0.05, tally
    assert tally["examples"] - tally["error TOML syntax"] - tally["accepted"] >= 5, tally


def test_random_text():
    tally: Counter[str] = Counter()

    @settings(FUZZ, max_examples=max(EXAMPLES // 5, 20))
    @given(text=st.text(max_size=200))
    def case(text):
        _tally(check_document(text), tally)

    case()
    print(f"random text: {dict(tally.most_common(6))}")
    # random text is never a scenario: it must all be refused with a one-line error (checked in
    # check_document); some of it is TOML and reaches the schema checks (measured: 1 of 50)
    assert tally["examples"] >= max(EXAMPLES // 10, 10), tally
    assert tally["accepted"] == 0, tally
    assert tally["examples"] - tally["error TOML syntax"] >= 1, tally


def test_accepted_documents_run_a_few_ticks():
    """Accepted documents also run a few lockstep ticks on the simulated bus: every tick of
    them, or a one-line error (measured with the CI seed: 4 of 24 accepted and ran)."""
    from bus_sim.runners.simbus_lockstep import run_simbus

    tally: Counter[str] = Counter()

    @settings(FUZZ, max_examples=24 if not LONG else 100)
    @given(tree=mutated_trees(max_mutations=2, ops=("perturb",)))
    def case(tree):
        text = toml_document(tree)
        tally["examples"] += 1
        if check_document(text) != "accepted":
            return
        scenario = _short(loads_scenario(text, source="<fuzz>", base_dir=WORKDIR), ticks=2)
        with time_bound(4 * CASE_TIMEOUT_S):
            try:
                run = run_simbus(scenario, None)
            except BessHilError as exc:
                assert "\n" not in str(exc)
                tally["one-line error"] += 1
                return
        assert run.result.ticks == scenario.timing.n_ticks + 1, run.result
        OUTCOMES["ran a few ticks"] += 1
        tally["ran a few ticks"] += 1

    case()
    print(f"perturbed, run on simbus: {dict(tally)}")
    assert tally["examples"] >= 12, tally
    assert tally["ran a few ticks"] >= 2, tally


@pytest.fixture(scope="module", autouse=True)
def _outcome_table():
    yield
    if OUTCOMES:
        total = sum(OUTCOMES.values())
        rows = "\n".join(f"  {n:6d}  {k}" for k, n in OUTCOMES.most_common())
        print(f"\nscenario fuzz: {total} documents\n{rows}")
        out = os.environ.get("BESS_HIL_FUZZ_REPORT")
        if out:
            Path(out).write_text(json.dumps(dict(OUTCOMES), indent=1, sort_keys=True))
