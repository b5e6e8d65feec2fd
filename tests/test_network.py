"""The DC network (``[network]``, bus_sim/plant/network/): a two-bus case against its closed-form
solution, ties with equal droop gains sharing the mismatch equally, the plant unchanged where
the set-points sum to the demand, the stated voltage limits as events, and bad input as one
line naming the field."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest

from bus_sim.core.plantguard import PlantGuard
from bus_sim.core.plantrun import PlantRun
from bus_sim.plant.network.droop import LoadLaw
from bus_sim.plant.network.flow import PowerFlow
from dbc.errors import ScenarioError
from hil_scenarios import shipped
from hil_scenarios.loader import loads_scenario

V_NOM = 380.0

#: Two nodes, constant loads (1/h), the ideal plant at 1 kW per 1/h.
TWO = """
name = "two"
[timing]
duration_h = 0.1
period_s = 10.0
[graph]
kind = "line"
[[nodes]]
id = 1
soc0 = 0.8
load = { kind = "constant", value = 0.3 }
[[nodes]]
id = 2
soc0 = 0.6
load = { kind = "constant", value = 0.5 }
"""


def _network(r: float, extra: str = "") -> str:
    return (
        f"[network]\nv_nom = {V_NOM}\npower_base_w = 1000.0\ndroop_v_per_w = 0.02\n{extra}"
        f"[[network.lines]]\nfrom = 1\nto = 2\nr_ohm = {r}\n"
    )


def _two_bus_closed_form(a1, a2, c1, c2, r):
    """(V1, V2, I) of two droop converters (P*_i - D_i = a_i W, 1/m_i = c_i W/V) on a line
    of r Ohm with constant-power loads: with I the line current from 1 to 2,
    V1 = (a1 + c1 V_nom) / (c1 + I), V2 = (a2 + c2 V_nom) / (c2 - I) and V1 - V2 = r I, a
    cubic in I; the physical root is the smallest."""
    big_a, big_b = a1 + c1 * V_NOM, a2 + c2 * V_NOM
    coeffs = [r, -r * (c2 - c1), -r * c1 * c2 - big_a - big_b, big_a * c2 - big_b * c1]
    roots = np.roots(coeffs)
    real = roots[np.abs(roots.imag) < 1e-9].real
    i = real[np.argmin(np.abs(real))]
    return big_a / (c1 + i), big_b / (c2 - i), i


def _flow(n, lines):
    return PowerFlow(n, lines, V_NOM), LoadLaw(["power"] * n, V_NOM, 0.7 * V_NOM)


def test_two_buses_against_the_closed_form():
    p_ref = np.array([900.0, 100.0])
    load = np.array([300.0, 650.0])
    c = np.array([1 / 0.02, 1 / 0.05])
    r = 0.8
    flow, law = _flow(2, [(0, 1, r)])
    big = np.full(2, 1e9)
    res = flow.solve(p_ref, c, -big, big, load, law, np.full(2, V_NOM))
    v1, v2, i = _two_bus_closed_form(*(p_ref - load), *c, r)
    assert res.converged
    assert res.v_bus == pytest.approx([v1, v2], rel=1e-12, abs=0)
    assert res.p_out == pytest.approx(p_ref + (V_NOM - np.array([v1, v2])) * c, rel=1e-10)
    assert res.p_loss[0] == pytest.approx(r * i * i, rel=1e-9)
    supply, demand = res.p_out.sum(), res.p_load.sum() + res.p_loss.sum()
    assert abs(supply - demand) <= 1e-9 * demand


def test_ties_with_equal_droop_share_the_mismatch_equally():
    """r = 0 everywhere (one electrical node), equal m: P_i = P*_i + (D - sum P*) / n, in the
    plant's loop (the ideal plant on the network, W through the scenario's base)."""
    text = (
        TWO.replace(
            "[[nodes]]\nid = 2",
            "[[nodes]]\nid = 3\nsoc0 = 0.5\nload = { kind = "
            '"constant", value = 0.1 }\n[[nodes]]\nid = 2',
        )  # fmt: skip
        + _network(0.0)
        + "[[network.lines]]\nfrom = 2\nto = 3\nr_ohm = 0.0\n"
    )
    s = loads_scenario(text, source="ties.toml")
    plant = PlantRun(s, PlantGuard(s, lambda *a, **k: None))
    u = np.array([0.2, 0.05, 0.4])  # sum 0.65 against a demand of 0.9 (1/h)
    out = plant.output(0.0, u)
    d = np.array([0.3, 0.1, 0.5])
    want = (u + (d.sum() - u.sum()) / 3) * 1000.0
    assert out.p_out_w == pytest.approx(want, rel=1e-10)
    assert np.ptp(out.v_bus) == 0.0 and out.p_loss_w == pytest.approx([0.0, 0.0])


@pytest.mark.parametrize("model", ["ideal", "thevenin"])
def test_with_setpoints_summing_to_the_demand_the_plant_is_unchanged(model):
    """Ties, sum P* = D at every sub-step (Case 1's loads held at their offsets): the run on
    the network equals the plant without one to 1e-12 (state and delivered power), over 200
    ticks of set-points that change every tick."""
    case1 = shipped("case1").read_text()
    base = re.sub(r"duration_h = [0-9.]+", "duration_h = 1.0", case1)
    base = re.sub(
        r'kind = "sine", offset = ([0-9.]+),[^}]*', r'kind = "constant", value = \1 ', base
    )
    assert base.count('"constant"') == 4
    plant_t = ""
    if model == "thevenin":  # no converter lag or ramp: P* is the set-point
        plant_t = '[plant]\nmodel = "thevenin"\nn_series = 14\neta_charge = 0.99\n'
    ties = "".join(
        f"[[network.lines]]\nfrom = {a}\nto = {b}\nr_ohm = 0.0\n"
        for a, b in ((1, 2), (2, 3), (3, 4))
    )
    bases = "" if model == "thevenin" else "power_base_w = 5180.0\n"
    net = f"[network]\nv_nom = 380.0\n{bases}{ties}"
    runs = []
    for extra in ("", net):
        s = loads_scenario(base + plant_t + extra, source="same.toml")
        runs.append((s, PlantRun(s, PlantGuard(s, lambda *a, **k: None))))
    (s, plain), (_, on_net) = runs
    from bus_sim.plant.loads import LoadSet

    loads = LoadSet(s.nodes)
    dt = s.timing.period_h
    rng = np.random.default_rng(7)
    for k in range(200):
        d = loads(k * dt)
        w = rng.dirichlet(np.ones(4))
        u = w * d.sum()  # sums to the demand
        a = plain.output(k * dt, u)
        b = on_net.output(k * dt, u)
        assert np.max(np.abs(a.delivered - b.delivered)) <= 1e-12
        plain.advance(u, dt, k * dt)
        on_net.advance(u, dt, k * dt)
        assert np.max(np.abs(plain.x - on_net.x)) <= 1e-12
    assert plain.soc.max() < 0.79  # the run moved
    assert on_net.network is not None and on_net.network.stats.max_balance <= 1e-9


def test_a_bus_leaving_its_limits_is_an_event_and_a_count():
    s = loads_scenario(TWO + _network(0.5, "v_min = 379.0\n"), source="limits.toml")
    events = []
    plant = PlantRun(s, PlantGuard(s, lambda kind, node=None, **d: events.append((kind, node, d))))
    dt = s.timing.period_h
    for k in range(3):  # no set-points: the droop carries 800 W, the voltage sags below 379 V
        plant.advance(np.zeros(2), dt, k * dt)
    for k in range(3, 6):  # the set-points take the load: back within
        plant.advance(np.array([0.3, 0.5]), dt, k * dt)
    starts = [e for e in events if e[0] == "bus_voltage" and e[2]["phase"] == "start"]
    ends = [e for e in events if e[0] == "bus_voltage" and e[2]["phase"] == "end"]
    assert {e[1] for e in starts} == {1, 2} and {e[1] for e in ends} == {1, 2}
    assert all(e[2]["v_bus"] < 379.0 and e[2]["limit"] == "v_min" for e in starts)
    summary = plant.network.summary()  # type: ignore[union-attr]
    assert summary["out_onsets"] == 2 and summary["out_bus_substeps"] == 6
    assert summary["v_low"][0] < 379.0


def test_a_lost_node_leaves_the_network_with_its_load():
    s = loads_scenario(TWO + _network(0.5), source="lost.toml")
    plant = PlantRun(s, PlantGuard(s, lambda *a, **k: None))
    assert plant.network is not None
    plant.network.alive = np.array([True, False])
    out = plant.output(0.0, np.array([0.1, 0.4]))
    assert out.p_out_w[1] == 0.0 and out.p_load_w[1] == 0.0
    assert out.p_out_w[0] == pytest.approx(300.0 + out.p_loss_w[0], rel=1e-9)


@pytest.mark.parametrize(
    ("extra", "field", "reason"),
    [
        ("[network]\nv_nom = 380.0\npower_base_w = 1.0\n", "network.lines", "missing required"),
        (_network(0.5).replace("power_base_w = 1000.0\n", ""), "network.power_base_w",
         "missing required"),
        (_network(0.5).replace("r_ohm = 0.5", "r_ohm = -1"), "network.lines[0].r_ohm", "outside"),
        (_network(0.5).replace("r_ohm = 0.5", "r_ohm = 1e-9"), "network.lines[0].r_ohm",
         "0: a tie"),
        (_network(0.5).replace("to = 2", "to = 7"), "network.lines[0].to", "not a node"),
        (_network(0.5).replace("to = 2", "to = 1"), "network.lines[0].to", "joins two buses"),
        (_network(0.5, "v_min = 390.0\n"), "network.v_min", "v_min = 390 V < v_nom"),
        (_network(0.5, 'load = "impedance"\n'), "network.load", "unknown load model"),
        (_network(0.5, "droop = 0.1\n"), "network.droop_v_per_w", "not both"),
        (_network(0.5, "drop = 0.1\n"), "network.drop", "did you mean 'droop'"),
        (_network(0.5, "[[network.buses]]\nnode = 2\ndroop = 2.0\n"), "network.buses[0].droop",
         "outside (0, 1]"),
    ],
)  # fmt: skip
def test_a_bad_network_field_is_one_line_naming_it(extra, field, reason):
    with pytest.raises(ScenarioError) as err:
        loads_scenario(TWO + extra, source="bad.toml")
    text = str(err.value)
    assert "\n" not in text and f"bad.toml: {field}: " in text and reason in text, text


def test_the_thevenin_plant_sets_the_base(tmp_path):
    text = TWO + '[plant]\nmodel = "thevenin"\nn_series = 14\n' + _network(0.5)
    with pytest.raises(ScenarioError, match=r"network\.power_base_w: the thevenin plant sets it"):
        loads_scenario(text, source="x.toml")
    s = loads_scenario(text.replace("power_base_w = 1000.0\n", ""), source="x.toml")
    assert [b.base_w for b in s.network.buses] == pytest.approx([5180.0, 5180.0])  # type: ignore[union-attr]


def test_the_command_line_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(TWO + _network(0.5).replace("r_ohm = 0.5", 'r_ohm = "x"'))
    out = subprocess.run(
        [sys.executable, "-m", "bus_sim", "run", str(bad), "-o", str(tmp_path / "x.mcap")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "network.lines[0].r_ohm: expected a number" in lines[0], lines
    ref = subprocess.run(
        [sys.executable, "-m", "bus_sim", "simulate", str(shipped("case4_network"))],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert ref.returncode == 2 and len(ref.stderr.strip().splitlines()) == 1
    assert "[plant] model = 'thevenin'" in ref.stderr or "[network]" in ref.stderr
