"""Scenario loading and validation: malformed files give one-line messages naming the field."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from dbc.errors import ScenarioError
from hil_scenarios import SCENARIO_DIR
from hil_scenarios.loader import load_scenario, loads_scenario
from hil_scenarios.model import MIN_RHO_INF

TIMING = """
[timing]
duration_h = 10.0
period_s = 10.0
"""
GRAPH = """
[graph]
kind = "ring"
"""
NODES = """
[[nodes]]
id = 1
soc0 = 0.8
load = { kind = "sine", offset = 0.06, amplitude = 0.01 }

[[nodes]]
id = 2
soc0 = 0.7
load = { kind = "sine", offset = 0.07, amplitude = 0.015 }

[[nodes]]
id = 3
soc0 = 0.6
load = { kind = "sine", offset = 0.05, amplitude = 0.01 }

[[nodes]]
id = 4
soc0 = 0.5
load = { kind = "sine", offset = 0.065, amplitude = 0.005 }
"""


def scenario(
    top: str = "",
    timing: str = TIMING,
    estimator: str = "",
    graph: str = GRAPH,
    nodes: str = NODES,
    extra: str = "",
) -> str:
    """A valid 4-node ring scenario (the checked parameters of docs/DESIGN.md section 1), pieces replaceable."""
    return "\n".join([top, timing, estimator, graph, nodes, extra])


def node(i: int, soc0: str = "0.6", load: str = "0.06", more: str = "") -> str:
    return f"[[nodes]]\nid = {i}\nsoc0 = {soc0}\nload = {load}\n{more}\n"


def two_nodes(load: str = "0.06", more: str = "") -> str:
    return node(1, load=load, more=more) + node(2)


# (case id, scenario text, expected field, key phrase of the reason)
BAD: list[tuple[str, str, str, str]] = [
    ("toml-syntax", scenario(top='name = "x"\na1 = \n'), "line 2", "TOML syntax error"),
    ("toml-syntax-late", scenario(extra="[[faults]\n"), "line", "TOML syntax error"),
    ("unknown-top-key", scenario(top='nmae = "x"'), "nmae", "did you mean 'name'"),
    ("unknown-top-key-far", scenario(top="colour = 3"), "colour", "unknown key 'colour'"),
    (
        "misspelled-node-key",
        scenario(nodes=NODES.replace("soc0 = 0.6", "sco0 = 0.6")),
        "nodes[2].sco0",
        "did you mean 'soc0'",
    ),
    (
        "misspelled-timing-key",
        scenario(timing="[timing]\nduration_h = 10.0\nperiod = 10.0\n"),
        "timing.period",
        "did you mean 'period_s'",
    ),
    (
        "misspelled-gain-override",
        scenario(estimator="[estimator.power]\nrho_0 = 0.1\n"),
        "estimator.power.rho_0",
        "did you mean 'rho0'",
    ),
    (
        "misspelled-pt-key",
        scenario(estimator="[estimator.prescribed_time]\nmu_mx = 10\n"),
        "estimator.prescribed_time.mu_mx",
        "did you mean 'mu_max'",
    ),
    (
        "misspelled-load-key",
        scenario(nodes=two_nodes(load='{ kind = "sine", ofset = 0.06, amplitude = 0.01 }')),
        "nodes[0].load.ofset",
        "did you mean 'offset'",
    ),
    (
        "misspelled-fault-key",
        scenario(extra='[[faults]]\nkind = "node_loss"\nnod = 3\nt_h = 5.0\n'),
        "faults[0].nod",
        "did you mean 'node'",
    ),
    (
        "wrong-type-string",
        scenario(nodes=NODES.replace("soc0 = 0.8", 'soc0 = "high"')),
        "nodes[0].soc0",
        "expected a number, got string 'high'",
    ),
    (
        "wrong-type-bool",
        scenario(timing="[timing]\nduration_h = true\nperiod_s = 10.0\n"),
        "timing.duration_h",
        "expected a number, got boolean",
    ),
    (
        "wrong-type-float-for-int",
        scenario(timing=TIMING + "substeps = 2.5\n"),
        "timing.substeps",
        "expected an integer",
    ),
    ("wrong-type-table", scenario(timing="timing = 5\n"), "timing", "expected a table"),
    (
        "missing-duration",
        scenario(timing="[timing]\nperiod_s = 10.0\n"),
        "timing.duration_h",
        "missing required key",
    ),
    ("missing-timing", scenario(timing=""), "timing", "missing required key"),
    (
        "missing-soc0",
        scenario(nodes=NODES.replace("soc0 = 0.6\n", "")),
        "nodes[2].soc0",
        "missing required key",
    ),
    (
        "missing-load",
        scenario(nodes=node(1) + "[[nodes]]\nid = 2\nsoc0 = 0.5\n"),
        "nodes[1].load",
        "missing required key",
    ),
    (
        "soc0-above-1",
        scenario(nodes=NODES.replace("soc0 = 0.8", "soc0 = 1.2")),
        "nodes[0].soc0",
        "outside [0, 1]",
    ),
    (
        "soc0-not-between-a2-a1",
        scenario(nodes=NODES.replace("soc0 = 0.8", "soc0 = 0.95")),
        "nodes[0].soc0",
        "not strictly between a2 = 0.1 and a1 = 0.9",
    ),
    (
        "soc0-at-a2",
        scenario(top="a2 = 0.5", nodes=NODES.replace("soc0 = 0.8", "soc0 = 0.8")),
        "nodes[3].soc0",
        "not strictly between a2 = 0.5",
    ),
    ("a2-above-a1", scenario(top="a1 = 0.5\na2 = 0.6"), "a2", "a2 = 0.6 must be below a1 = 0.5"),
    ("a1-outside", scenario(top="a1 = 1.5"), "a1", "outside [0, 1]"),
    (
        "node-id-zero",
        scenario(nodes=NODES.replace("id = 1\n", "id = 0\n")),
        "nodes[0].id",
        "outside the CANopen range 1..127",
    ),
    (
        "node-id-128",
        scenario(nodes=NODES.replace("id = 4\n", "id = 128\n")),
        "nodes[3].id",
        "node id 128 is outside the CANopen range 1..127",
    ),
    (
        "duplicate-node-id",
        scenario(nodes=NODES.replace("id = 2\n", "id = 1\n")),
        "nodes[1].id",
        "duplicate node id 1 (also nodes[0])",
    ),
    ("one-node", scenario(nodes=node(1)), "nodes", "at least 2 nodes, got 1"),
    (
        "edge-unknown-node",
        scenario(graph='[graph]\nkind = "edges"\nedges = [[1, 2], [2, 9], [3, 4], [1, 4]]\n'),
        "graph.edges[1]",
        "node 9 is not one of the nodes",
    ),
    (
        "edge-self-loop",
        scenario(graph='[graph]\nkind = "edges"\nedges = [[1, 2], [3, 3]]\n'),
        "graph.edges[1]",
        "self-loop on node 3",
    ),
    (
        "edge-duplicate",
        scenario(graph='[graph]\nkind = "edges"\nedges = [[1, 2], [2, 3], [2, 1], [3, 4]]\n'),
        "graph.edges[2]",
        "duplicate edge 2-1 (also graph.edges[0])",
    ),
    (
        "edge-not-a-pair",
        scenario(graph='[graph]\nkind = "edges"\nedges = [[1, 2, 3]]\n'),
        "graph.edges[0]",
        "expected a [node, node] pair",
    ),
    (
        "graph-disconnected",
        scenario(graph='[graph]\nkind = "edges"\nedges = [[1, 2], [3, 4]]\n'),
        "graph.edges",
        "disconnected: node(s) 3, 4 cannot be reached from node 1",
    ),
    (
        "random-without-seed",
        scenario(graph='[graph]\nkind = "random"\np = 0.3\n'),
        "graph.seed",
        "a random graph needs a seed",
    ),
    (
        "seed-on-ring",
        scenario(graph='[graph]\nkind = "ring"\nseed = 3\n'),
        "graph.seed",
        "not used by graph kind 'ring'",
    ),
    (
        "star-center-unknown",
        scenario(graph='[graph]\nkind = "star"\ncenter = 7\n'),
        "graph.center",
        "node 7 is not one of the nodes",
    ),
    (
        "unknown-graph-kind",
        scenario(graph='[graph]\nkind = "rign"\n'),
        "graph.kind",
        "unknown graph kind 'rign'; did you mean 'ring'",
    ),
    (
        "unknown-estimator-kind",
        scenario(estimator='[estimator]\nkind = "pcc"\n'),
        "estimator.kind",
        "unknown estimator kind 'pcc'; did you mean 'ppc'",
    ),
    (
        "unknown-escape-response",
        scenario(estimator='[estimator]\non_escape = "ignore"\n'),
        "estimator.on_escape",
        "'ignore' is not one of 'reopen', 'saturate'",
    ),
    (
        "compare-duplicate-of-kind",
        scenario(estimator='[estimator]\nkind = "ppc"\ncompare = ["linear", "ppc"]\n'),
        "estimator.compare[1]",
        "main estimator kind already",
    ),
    (
        "unknown-load-kind",
        scenario(nodes=two_nodes(load='{ kind = "square", value = 0.06 }')),
        "nodes[0].load.kind",
        "unknown load kind 'square'",
    ),
    (
        "load-key-of-other-kind",
        scenario(nodes=two_nodes(load='{ kind = "constant", value = 0.06, amplitude = 0.1 }')),
        "nodes[0].load.amplitude",
        "not used by load kind 'constant'",
    ),
    (
        # power channel D(0) = 0.06, 0.07, 0.05, 0.065 on the ring: widest edge |0.07 - 0.05|
        "rho0-below-disagreement",
        scenario(estimator="[estimator.power]\nrho0 = 0.01\n"),
        "estimator.power.rho0",
        "rho0 = 0.01 is not above the initial disagreement 0.02 of the power channel",
    ),
    (
        # SoC channel: E(0) = 0.8, 0.7, 0.6, 0.5; edge 4-1 has |0.8 - 0.5| = 0.3
        "rho0-soc-below-disagreement",
        scenario(estimator="[estimator]\nrho0 = 0.25\n"),
        "estimator.rho0",
        "not above the initial disagreement 0.3 of the soc channel",
    ),
    (
        "rho0-not-a-number",
        scenario(estimator='[estimator]\nrho0 = "big"\n'),
        "estimator.rho0",
        "expected a number or 'auto'",
    ),
    (
        "rho-inf-below-min",
        scenario(estimator="[estimator]\nrho_inf = 1e-4\n"),
        "estimator.rho_inf",
        "DBC resolution 1e-5 of estimate and power signals must be 100x finer",
    ),
    (
        "rho-inf-above-rho0",
        scenario(estimator="[estimator.soc]\nrho0 = 0.4\nrho_inf = 0.45\n"),
        "estimator.soc.rho0",
        "rho0 = 0.4 must be above rho_inf = 0.45",
    ),
    (
        "k-r-not-above-lambda",
        scenario(estimator="[estimator]\nk_r = 1.5\nlambda = 2.0\n"),
        "estimator.k_r",
        "the paper needs k_r > lambda",
    ),
    (
        "k-r-equal-lambda-override",
        scenario(estimator="[estimator.soc]\nk_r = 2.0\n"),
        "estimator.soc.k_r",
        "k_r = 2 must exceed lambda = 2",
    ),
    (
        "negative-k",
        scenario(estimator="[estimator]\nk = -1e-3\n"),
        "estimator.k",
        "k = -0.001 must be positive",
    ),
    (
        "zero-lambda",
        scenario(estimator="[estimator.power]\nlambda = 0\n"),
        "estimator.power.lambda",
        "must be positive",
    ),
    (
        "zero-linear-k",
        scenario(estimator="[estimator.linear]\nk = 0\n"),
        "estimator.linear.k",
        "must be positive",
    ),
    (
        "period-zero",
        scenario(timing="[timing]\nduration_h = 10.0\nperiod_s = 0\n"),
        "timing.period_s",
        "must be positive",
    ),
    (
        "period-longer-than-run",
        scenario(timing="[timing]\nduration_h = 0.01\nperiod_s = 60\n"),
        "timing.period_s",
        "longer than the run",
    ),
    ("substeps-zero", scenario(timing=TIMING + "substeps = 0\n"), "timing.substeps", "at least 1"),
    (
        "bitrate-unknown",
        scenario(timing=TIMING + "bitrate = 100000\n"),
        "timing.bitrate",
        "bitrate 100000 is not one of 125000, 250000, 500000, 1000000",
    ),
    (
        "steps-not-increasing",
        scenario(nodes=two_nodes(load='{ kind = "steps", times = [0, 3, 2], values = [1, 2, 3] }')),
        "nodes[0].load.times[2]",
        "times must increase: 2 is not after 3",
    ),
    (
        "steps-lengths-differ",
        scenario(nodes=two_nodes(load='{ kind = "steps", times = [0, 3], values = [0.1] }')),
        "nodes[0].load.values",
        "1 value(s) for 2 time(s)",
    ),
    (
        "points-not-pairs",
        scenario(nodes=two_nodes(load='{ kind = "piecewise_linear", points = [[0, 1], [2]] }')),
        "nodes[0].load.points[1]",
        "expected a [t_h, value] pair",
    ),
    (
        "csv-missing",
        scenario(nodes=two_nodes(load='{ kind = "csv", file = "nope.csv" }')),
        "nodes[0].load.file",
        "CSV file 'nope.csv' not found",
    ),
    (
        "csv-bad-row",
        scenario(nodes=two_nodes(load='{ kind = "csv", file = "bad.csv" }')),
        "nodes[0].load.file",
        "bad.csv row 4: expected 'time_h,value' (two numbers), got '2.0,abc'",
    ),
    (
        "csv-not-increasing",
        scenario(nodes=two_nodes(load='{ kind = "csv", file = "backwards.csv" }')),
        "nodes[0].load.file",
        "backwards.csv row 2: time 0.5 is not after the previous row's 1",
    ),
    (
        "fault-unknown-node",
        scenario(extra='[[faults]]\nkind = "node_loss"\nnode = 9\nt_h = 5.0\n'),
        "faults[0].node",
        "node 9 is not one of the nodes",
    ),
    (
        "fault-time-outside-run",
        scenario(extra='[[faults]]\nkind = "node_loss"\nnode = 3\nt_h = 12.0\n'),
        "faults[0].t_h",
        "t_h = 12 h is outside the run [0, 10) h",
    ),
    (
        "fault-end-before-start",
        scenario(extra='[[faults]]\nkind = "frame_loss"\nt_start_h = 5.0\nt_end_h = 4.0\n'),
        "faults[0].t_end_h",
        "must be after the start 5 h",
    ),
    (
        "fault-unknown-kind",
        scenario(extra='[[faults]]\nkind = "node_los"\nnode = 3\nt_h = 5.0\n'),
        "faults[0].kind",
        "unknown fault kind 'node_los'; did you mean 'node_loss'",
    ),
    (
        "fault-without-node",
        scenario(extra='[[faults]]\nkind = "node_loss"\nt_h = 5.0\n'),
        "faults[0].node",
        "a node_loss fault names a node",
    ),
    (
        "kwh-missing-capacity",
        scenario(top='units = "kwh"', nodes=node(1, more="rating_kw = 50") + node(2)),
        "nodes[0].capacity_kwh",
        "missing required key with units = 'kwh'",
    ),
    (
        "kwh-rating-in-proportional-form",
        scenario(top='units = "kwh"', nodes=two_nodes(more="capacity_kwh = 100\nrating = 1.0")),
        "nodes[0].rating",
        "give the rating in kW as rating_kw",
    ),
    (
        "capacity-in-proportional-units",
        scenario(nodes=two_nodes(more="capacity_kwh = 100")),
        "nodes[0].capacity_kwh",
        "capacity_kwh needs units = 'kwh'",
    ),
    ("unknown-units", scenario(top='units = "kw"'), "units", "unknown units 'kw'"),
    (
        "defaults-unknown-key",
        scenario(top="[defaults]\nratng = 1.0\n"),
        "defaults.ratng",
        "did you mean 'rating'",
    ),
    (
        "defaults-bad-value",
        scenario(top="[defaults]\nrating = -1.0\n"),
        "defaults.rating",
        "rating = -1 must be positive",
    ),
]


@pytest.fixture
def csv_dir(tmp_path: Path) -> Path:
    (tmp_path / "bad.csv").write_text("time_h,value\n0.0,0.06\n1.0,0.07\n2.0,abc\n")
    (tmp_path / "backwards.csv").write_text("1.0,0.06\n0.5,0.07\n")
    return tmp_path


@pytest.mark.parametrize(("text", "field", "phrase"), [c[1:] for c in BAD], ids=[c[0] for c in BAD])
def test_malformed_scenario(text: str, field: str, phrase: str, csv_dir: Path) -> None:
    with pytest.raises(ScenarioError) as info:
        loads_scenario(text, source="bad.toml", base_dir=csv_dir)
    err = info.value
    msg = str(err)
    assert "\n" not in msg
    assert msg == f"bad.toml: {err.field}: {err.reason}"
    if field.startswith("line") and field != "line":
        assert err.field == field
    else:
        assert err.field.startswith(field)
    assert phrase in err.reason, msg


def test_enough_malformed_cases() -> None:
    assert len(BAD) >= 20
    assert len({c[0] for c in BAD}) == len(BAD)


def test_syntax_error_names_the_line() -> None:
    text = 'name = "x"\n\n[timing]\nduration_h = 10.0\nperiod_s = = 3\n'
    with pytest.raises(ScenarioError) as info:
        loads_scenario(text, source="s.toml")
    assert info.value.field == "line 5"
    assert "column" in info.value.reason


def test_missing_file_is_a_scenario_error(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario(tmp_path / "absent.toml")
    assert info.value.field == "file"
    assert "no such file" in str(info.value)


# ---- valid scenarios -----------------------------------------------------------------------


def test_case1_like_scenario_loads_with_defaults(tmp_path: Path) -> None:
    path = tmp_path / "mycase.toml"
    path.write_text(scenario())
    sc = load_scenario(path)
    assert sc.name == "mycase"
    assert sc.source == str(path)
    assert sc.text == path.read_text()
    assert sc.node_ids == [1, 2, 3, 4]
    assert sc.edges == ((1, 2), (1, 4), (2, 3), (3, 4))
    assert (sc.a1, sc.a2) == (0.9, 0.1)
    assert sc.timing.period_s == 10.0 and sc.timing.substeps == 20
    assert sc.timing.bitrate == 500_000 and sc.timing.silence_ticks == 3
    assert sc.timing.n_ticks == 3600
    est = sc.estimator
    assert est.kind == "ppc" and est.compare == ()
    assert est.power.k == 3e-3 and est.power.k_r == 5.0 and est.power.lam == 2.0
    assert est.power.rho_inf == 0.005
    # rho0 auto = 2 * initial disagreement + rho_inf, per channel
    assert est.power.rho0 == pytest.approx(2 * 0.02 + 0.005)
    assert est.soc.rho0 == pytest.approx(2 * 0.3 + 0.005)
    assert sc.nodes[1].load.kind == "sine" and sc.nodes[1].load.amplitude == 0.015
    assert sc.nodes[0].k_e == 1.0 and sc.nodes[0].rating == 1.0
    assert sc.warnings == ()
    assert sc.neighbours(1) == [2, 4]


def test_per_channel_overrides_and_comparators() -> None:
    est = """
[estimator]
kind = "ppc"
compare = ["prescribed_time", "linear"]
k = 2e-3
rho0 = 0.5
[estimator.power]
rho0 = 0.1
k_r = 6.0
[estimator.linear]
k = 2.0
[estimator.prescribed_time]
alpha = 0.5
t_p = 2.0
"""
    sc = loads_scenario(scenario(estimator=est))
    e = sc.estimator
    assert e.compare == ("prescribed_time", "linear")
    assert e.power.rho0 == 0.1 and e.soc.rho0 == 0.5
    assert e.power.k_r == 6.0 and e.soc.k_r == 5.0
    assert e.power.k == e.soc.k == 2e-3
    assert e.linear_k == 2.0
    assert e.prescribed_time.alpha == 0.5 and e.prescribed_time.t_p == 2.0
    assert e.prescribed_time.mu_max == 50.0


def test_kwh_units_convert_to_proportional() -> None:
    nodes = """
[defaults]
capacity_kwh = 200.0

[[nodes]]
id = 10
soc0 = 0.8
capacity_kwh = 100.0
rating_kw = 50.0
load = { kind = "sine", offset = 6.0, amplitude = 1.0, omega = 2.0, phase = 0.5 }

[[nodes]]
id = 20
soc0 = 0.7
load = { kind = "steps", times = [0.0, 4.0], values = [10.0, 20.0] }

[[nodes]]
id = 30
soc0 = 0.6
load = 12.0
"""
    sc = loads_scenario(scenario(top='units = "kwh"', nodes=nodes))
    n1, n2, n3 = sc.nodes
    assert n1.k_e == pytest.approx(0.01)
    assert n1.rating == pytest.approx(0.5)
    assert n1.load.offset == pytest.approx(0.06) and n1.load.amplitude == pytest.approx(0.01)
    assert n1.load.omega == 2.0 and n1.load.phase == 0.5  # not scaled
    assert n2.k_e == pytest.approx(1 / 200)
    assert n2.rating == pytest.approx(1.0)  # default 1 C
    assert n2.load.values == pytest.approx((0.05, 0.1))
    assert n3.load.kind == "constant" and n3.load.value == pytest.approx(0.06)
    # power disagreement on the ring 10-20-30: D(0) = 0.06 + 0.01 sin(0.5), 0.05, 0.06
    d1 = 0.06 + 0.01 * math.sin(0.5)
    assert sc.estimator.power.rho0 == pytest.approx(2 * max(d1 - 0.05, 0.01) + 0.005)
    assert any("nodes[1].load" in w and "Assumption 1" in w for w in sc.warnings)


def test_defaults_apply_to_every_node() -> None:
    nodes = """
[defaults]
rating = 0.5
load = { kind = "constant", value = 0.05 }

[[nodes]]
id = 1
soc0 = 0.8

[[nodes]]
id = 2
soc0 = 0.6
rating = 0.25
"""
    sc = loads_scenario(scenario(nodes=nodes))
    assert [n.rating for n in sc.nodes] == [0.5, 0.25]
    assert all(n.load.value == 0.05 for n in sc.nodes)
    # no power disagreement: auto rho0 falls back to 2 * rho_inf
    assert sc.estimator.power.rho0 == pytest.approx(0.01)


@pytest.mark.parametrize(
    ("graph", "edges"),
    [
        ('kind = "ring"', ((1, 2), (1, 4), (2, 3), (3, 4))),
        ('kind = "line"', ((1, 2), (2, 3), (3, 4))),
        ('kind = "star"', ((1, 2), (1, 3), (1, 4))),
        ('kind = "star"\ncenter = 3', ((1, 3), (2, 3), (3, 4))),
        ('kind = "complete"', ((1, 2), (1, 3), (1, 4), (2, 3), (2, 4), (3, 4))),
        (
            'kind = "edges"\nedges = [[2, 1], [3, 2], [4, 3], [1, 3]]',
            ((1, 2), (1, 3), (2, 3), (3, 4)),
        ),
    ],
)
def test_graphs_by_kind(graph: str, edges: tuple[tuple[int, int], ...]) -> None:
    sc = loads_scenario(
        scenario(graph=f"[graph]\n{graph}\n", estimator="[estimator]\nrho0 = 1.0\n")
    )
    assert sc.edges == edges


def test_random_graph_reproducible_by_seed() -> None:
    nodes = "".join(node(i, soc0=str(0.5 + 0.01 * i)) for i in range(1, 13))

    def edges(seed: int) -> tuple[tuple[int, int], ...]:
        g = f'[graph]\nkind = "random"\np = 0.2\nseed = {seed}\n'
        return loads_scenario(scenario(graph=g, nodes=nodes)).edges

    assert edges(7) == edges(7)
    assert any(edges(s) != edges(7) for s in (1, 2, 3))


def test_load_kinds_and_csv(tmp_path: Path) -> None:
    (tmp_path / "load.csv").write_text("time_h,value\n# comment\n0,0.05\n\n1.5,0.07\n3,0.06\n")
    nodes = (
        node(1, load='{ kind = "csv", file = "load.csv" }')
        + node(2, load='{ kind = "piecewise_linear", points = [[0, 0.05], [2, 0.08]] }')
        + node(3, load='{ kind = "constant", value = 0.04 }')
    )
    path = tmp_path / "loads.toml"
    path.write_text(scenario(nodes=nodes))
    sc = load_scenario(path)
    csv = sc.nodes[0].load
    assert csv.kind == "csv" and csv.source == "load.csv"
    assert csv.points == ((0.0, 0.05), (1.5, 0.07), (3.0, 0.06))
    assert sc.nodes[1].load.points == ((0.0, 0.05), (2.0, 0.08))
    assert sc.nodes[2].load.value == 0.04
    assert sc.warnings == ()


def test_coarse_period_is_a_warning_not_an_error() -> None:
    timing = "[timing]\nduration_h = 10.0\nperiod_s = 60.0\nsubsteps = 1\n"
    sc = loads_scenario(scenario(timing=timing))
    assert sc.timing.period_s == 60.0
    assert any("stability estimate" in w for w in sc.warnings)


def test_faults_table() -> None:
    faults = """
[[faults]]
kind = "node_loss"
node = 3
t_h = 5.0

[[faults]]
kind = "frame_loss"
t_start_h = 1.0
t_end_h = 2.0
rate = 0.2
"""
    sc = loads_scenario(scenario(extra=faults))
    f0, f1 = sc.faults
    assert (f0.kind, f0.node, f0.t_start_h, f0.t_end_h) == ("node_loss", 3, 5.0, None)
    assert (f1.kind, f1.node, f1.t_start_h, f1.t_end_h) == ("frame_loss", None, 1.0, 2.0)
    assert f1.params == {"rate": 0.2}


def test_min_rho_inf_is_accepted() -> None:
    sc = loads_scenario(scenario(estimator=f"[estimator]\nrho_inf = {MIN_RHO_INF}\n"))
    assert sc.estimator.power.rho_inf == MIN_RHO_INF


def test_shipped_scenarios_load() -> None:
    shipped = sorted(SCENARIO_DIR.glob("*.toml"))
    if not shipped:
        pytest.skip("no shipped scenarios yet")
    for path in shipped:
        sc = load_scenario(path)
        assert sc.n >= 2


def test_format_reference_example_loads() -> None:
    text = (SCENARIO_DIR / "FORMAT.md").read_text()
    example = text.split("```toml\n")[-1].split("```")[0]
    sc = loads_scenario(example, source="FORMAT.md")
    assert sc.name == "case1" and sc.n == 4 and sc.warnings == ()
