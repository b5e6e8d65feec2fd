"""case4_network (hil_scenarios/case4_network.toml) on the bus, a short cut of it: at every tick
supply equals demand plus line losses (relative 1e-6), the log carries the network's fields
only with a ``[network]``, each node measures its bus's load, the summary has the network's
lines and ``report`` its figure."""

from __future__ import annotations

import numpy as np
import pytest

from bus_sim.cli.summary import guard_lines
from bus_sim.mcaplog import iter_json
from bus_sim.runners import run_in_loop
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario
from hil_scenarios.variants import cut_duration as with_duration

NETWORK_FIELDS = {"v_bus", "p_ref_w", "p_out_w", "p_load_w", "p_loss_w", "p_loss_batt_w"}


@pytest.fixture(scope="module")
def case4_run(tmp_path_factory):
    scenario = with_duration(load_scenario(shipped("case4_network")), 0.1)
    path = tmp_path_factory.mktemp("net") / "case4_network.mcap"
    result = run_in_loop(scenario, str(path), interface="virtual", channel="net-case4")
    assert result.timeouts == 0
    return scenario, result, path, [rec for _, _, rec in iter_json(str(path), "/sim/truth")]


def test_supply_equals_demand_plus_line_losses_at_every_tick(case4_run):
    scenario, _, _, truth = case4_run
    assert len(truth) == 37 and scenario.network is not None
    assert len(truth[0]["p_loss_w"]) == len(scenario.network.lines) == 11
    for rec in truth:
        supply = sum(rec["p_out_w"])
        demand = sum(rec["p_load_w"])
        losses = sum(rec["p_loss_w"])
        assert abs(supply - demand - losses) <= 1e-6 * demand, rec["tick"]
        assert all(x >= 0.0 for x in rec["p_loss_w"]) and min(rec["p_loss_batt_w"]) > 0.0
        assert 342.0 < min(rec["v_bus"]) <= max(rec["v_bus"]) < 418.0
    # the droop carries the load while the converters' references ramp from zero
    first = truth[0]
    assert sum(first["p_ref_w"]) < 0.5 * sum(first["p_out_w"]) and min(first["v_bus"]) < 375.0
    # constant-power loads: each node's measured load is its profile, in W at its bus
    last = truth[-1]
    assert np.allclose(np.multiply(last["load"], 5180.0), last["p_load_w"], rtol=1e-12)


def test_the_summary_and_the_report_show_the_network(case4_run, tmp_path):
    scenario, result, path, _ = case4_run
    lines = guard_lines(result)
    text = "\n".join(lines)
    assert "network: 12 buses, 11 lines" in text and "within the limits 342 .. 418 V" in text
    assert "the paper's sum P* - sum D" in text and "sum p_out - sum p_load" in text
    assert "battery losses (R0, RC)" in text and "NOT converged" not in text
    assert result.network["max_balance"] <= 1e-8
    from bus_sim.report.network import network_figures

    figures = network_figures(str(path), scenario)
    assert [name for name, _, _ in figures] == ["network"]
    figures[0][1].savefig(tmp_path / "network.png")
    assert (tmp_path / "network.png").stat().st_size > 10_000


def test_a_scenario_without_a_network_logs_no_network_field(tmp_path):
    scenario = with_duration(load_scenario(shipped("case1_battery")), 0.01)
    path = tmp_path / "plain.mcap"
    result = run_in_loop(scenario, str(path), interface="virtual", channel="net-plain")
    assert result.network is None
    for _, _, rec in iter_json(str(path), "/sim/truth"):
        assert not NETWORK_FIELDS & set(rec)


def test_summary_json_has_the_network_and_its_mismatch_is_the_line_losses(tmp_path):
    """``--summary-json`` of a network run has ``network``: the network's mismatch, sum p_out -
    sum p_load, is its line losses (the largest of each over the run); a run without one has
    no ``network`` key."""
    import json

    from bus_sim.cli import main

    text = shipped("case4_network").read_text(encoding="utf-8")
    scenario = tmp_path / "net.toml"
    scenario.write_text(text.replace("duration_h = 10.0", "duration_h = 0.02"), encoding="utf-8")
    assert "duration_h = 0.02" in scenario.read_text(encoding="utf-8")
    out = tmp_path / "summary.json"
    code = main(["run", str(scenario), "-q", "-o", str(tmp_path / "n.mcap"),
                 "--summary-json", str(out)])  # fmt: skip
    assert code == 0
    network = json.loads(out.read_text(encoding="utf-8"))["network"]
    assert network["buses"] == 12 and network["lines"] == 11
    assert network["max_mismatch_w"] == pytest.approx(network["max_line_w"], rel=1e-6)
    assert 0.0 < network["max_line_w"] < 1.0 and network["max_balance"] <= 1e-8
    plain = tmp_path / "plain.json"
    main(["run", str(shipped("case1")), "-q", "--duration-h", "0.01", "-o",
          str(tmp_path / "p.mcap"), "--summary-json", str(plain)])  # fmt: skip
    assert "network" not in json.loads(plain.read_text(encoding="utf-8"))
