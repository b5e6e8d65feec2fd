"""CAN in the loop on the python-can virtual bus: Cases 1, 3, 4 from the MCAP log alone.

Parity tolerance with the fixed-step reference runner (same information pattern, no CAN),
derived from the DBC scaling: every value crossing the bus (SoC, Load, estimates, set-points) is
rounded to its 1e-5 grid, an error of at most q = 5e-6 per value and per tick. An estimate is
its own quantised measurement plus a consensus average of quantised neighbour values, so it
carries a few q (measured: 3e-5 on Case 1, 1.2e-4 on Case 4 where 12 nodes average
their errors over a diameter of 4); we allow 40 q = 2e-4 on Phat, and on Ehat = z + E that plus
the SoC tolerance (Ehat inherits the SoC deviation). The SoC integrates the
quantised set-points: N ticks of dt h with at most q each, a random walk of about
q * dt * sqrt(N) and at most q * dt * N = 5e-5 over Case 1's 3600 ticks of 1/360 h, plus the
set-point differences the estimate deviations cause; we allow 5e-4. Set-points are compared in
the supply window (before the first BESS reaches a2), where they are a smooth function of
the estimates: 2e-3.
"""

from __future__ import annotations

import json

import cantools
import numpy as np
import pytest

from bms_node.codec import SIGNALS, get_codec
from bms_node.graph import diameter
from bus_sim.log_trace import load_run
from bus_sim.mcap_can import McapReader, iter_json
from bus_sim.metrics import compute, format_table
from bus_sim.reference import simulate
from bus_sim.runners import run as run_scenario
from bus_sim.runners import run_in_loop
from dbc import dbc_path
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario

ESTIMATE_TOL = 2e-4
SOC_TOL = 5e-4
POWER_TOL = 2e-3


@pytest.fixture(scope="module")
def case1_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("bus") / "case1.mcap"
    result = run_in_loop(load_scenario(shipped("case1")), str(path))
    return path, result


def _assert_properties(m, live_diameter, rho_inf):
    assert m.funnel_held and m.violations == 0, m
    assert m.bound_power == pytest.approx(live_diameter * rho_inf / 2)
    assert m.err_power <= m.bound_power and m.err_soc <= m.bound_soc
    assert m.reach_spread_min <= 1.0
    assert m.mismatch <= m.bound_mismatch


def _assert_parity(trace, ref):
    assert trace.t.shape == ref.t.shape
    assert (trace.alive == ref.alive).all()
    live = ref.alive  # a lost node's estimates are not compared
    assert np.abs(trace.phat - ref.phat)[live].max() < ESTIMATE_TOL
    # Ehat = z + E carries the SoC deviation on top of its own
    assert np.abs(trace.ehat - ref.ehat)[live].max() < ESTIMATE_TOL + SOC_TOL
    assert np.abs(trace.soc - ref.soc)[live].max() < SOC_TOL
    first = np.argmax((ref.soc <= 0.1 + 1e-3).any(axis=1))
    window = slice(0, max(first - 90, 1))  # 90 ticks = 15 min before the first reaches a2
    assert np.abs(trace.power[window] - ref.power[window]).max() < POWER_TOL


def test_case1_through_the_bus(case1_log):
    path, result = case1_log
    assert result.timeouts == 0 and not result.drops
    run = load_run(str(path))
    assert not run.truncated
    m = compute(run.trace, run.scenario)
    print(format_table([m]))
    sc = run.scenario
    _assert_properties(m, diameter(sc.node_ids, sc.edges), sc.estimator.power.rho_inf)
    assert run.frame_counts["Sync"] == sc.timing.n_ticks + 1
    assert run.frame_counts["Cmd"] == run.frame_counts["Est"] == 4 * (sc.timing.n_ticks + 1)
    beats = 4 * (sc.timing.n_ticks // 10 + 1)
    assert run.frame_counts["Diag"] == run.frame_counts["Heartbeat"] == beats
    ref = simulate(sc, "fixed")
    _assert_parity(run.trace, ref)


def test_case1_bus_max_xi_per_channel_matches_the_reference(case1_log):
    """The Diag frames carry max |xi| per channel: the bus run's figures are the reference's
    (0.452 power, 0.968 SoC), not one value counted against both channels."""
    path, _ = case1_log
    run = load_run(str(path))
    m = compute(run.trace, run.scenario)
    ref = compute(simulate(run.scenario), run.scenario)
    assert ref.max_xi_power == pytest.approx(0.452, abs=5e-4)
    assert ref.max_xi_soc == pytest.approx(0.968, abs=5e-4)
    assert abs(m.max_xi_power - ref.max_xi_power) < 0.05, (m.max_xi_power, ref.max_xi_power)
    assert abs(m.max_xi_soc - ref.max_xi_soc) < 0.05, (m.max_xi_soc, ref.max_xi_soc)
    # the nodes' own reports, as the log holds them, per node
    assert set(run.diagnostics) == set(run.scenario.node_ids)
    for diag in run.diagnostics.values():
        assert diag["FunnelViolations"] == 0 and diag["DroppedFrames"] == 0
        assert diag["Neighbours"] == 2  # a ring of 4


def test_case3_through_the_bus(tmp_path):
    sc = load_scenario(shipped("case3"))
    path = tmp_path / "case3.mcap"
    run_in_loop(sc, str(path))
    run = load_run(str(path))
    m = compute(run.trace, run.scenario)
    print(format_table([m]))
    remaining = [i for i in sc.node_ids if i != 3]
    edges = [(a, b) for a, b in sc.edges if 3 not in (a, b)]
    _assert_properties(m, diameter(remaining, edges), sc.estimator.power.rho_inf)
    assert len(m.reach_times_h) == 3
    events = [rec for _, _, rec in iter_json(str(path), "/sim/events")]
    assert events and events[0]["kind"] == "node_loss" and events[0]["node"] == 3
    _assert_parity(run.trace, simulate(sc, "fixed"))


def test_case4_through_the_bus(tmp_path):
    # on the simulated bus: python-can's virtual bus gives the same frames
    # (tests/test_simbus_run.py::test_simbus_equals_virtual) at several times the cost
    sc = load_scenario(shipped("case4"))
    path = tmp_path / "case4.mcap"
    run_scenario(sc, str(path), interface="simbus")
    run = load_run(str(path))
    m = compute(run.trace, run.scenario)
    print(format_table([m]))
    _assert_properties(m, diameter(sc.node_ids, sc.edges), sc.estimator.power.rho_inf)
    assert len(m.reach_times_h) == 12
    _assert_parity(run.trace, simulate(sc, "fixed"))


def test_log_opens_with_mcap_reader_and_raw_frames_decode_with_plain_cantools(case1_log):
    from mcap.reader import make_reader

    path, _ = case1_log
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {ch.topic for ch in summary.channels.values()}
        assert {"/sim/truth", "/sim/events", "/signals/Est/1", "/signals/Sync"} <= topics
        assert any(t.startswith("/can/") for t in topics)
        metadata = {m.name for m in reader.iter_metadata()}
        assert {"scenario", "versions", "run"} <= metadata
        decoded_topic = {}
        for _schema, _channel, message in reader.iter_messages(topics=["/signals/Est/2"]):
            rec = json.loads(message.data)
            decoded_topic[rec["tick"]] = rec
    db = cantools.database.load_file(str(dbc_path()))
    codec = get_codec()
    tick = None
    checked = 0
    for msg in McapReader(str(path)):
        parsed = codec.parse_id(msg.arbitration_id)
        if parsed and parsed[0] == "Sync":
            tick = db.get_message_by_name("Sync").decode(msg.data)["Tick"]
        if parsed != ("Est", 2):
            continue
        # every node's frames are messages of their own in the DBC
        dbc_msg = db.get_message_by_frame_id(msg.arbitration_id)
        assert dbc_msg.name == "Est_2"
        plain = dbc_msg.decode(msg.data)
        rec = decoded_topic[tick]
        for name in SIGNALS["Est"]:
            assert plain[name] == pytest.approx(rec[name], abs=1e-12)
        checked += 1
    assert checked == len(decoded_topic) > 3000


def test_two_runs_give_identical_raw_frame_streams(case1_log, tmp_path):
    path, _ = case1_log
    again = tmp_path / "again.mcap"
    run_in_loop(load_scenario(shipped("case1")), str(again))

    def stream(p):
        return [(m.timestamp, m.arbitration_id, bytes(m.data), m.is_rx) for m in McapReader(str(p))]

    a, b = stream(path), stream(again)
    assert len(a) == len(b) > 40000
    assert a == b


def test_reopened_funnel_on_the_bus_matches_the_reference(tmp_path):
    from test_reference_cases import _step_load_scenario

    sc = _step_load_scenario("reopen", duration_h=6.0)
    path = tmp_path / "step.mcap"
    run_in_loop(sc, str(path))
    run = load_run(str(path))
    ref = simulate(sc, "fixed")
    # the step puts |xi| at ~20 for a moment; then both re-open the same funnels
    late = ref.t > 5.6
    assert np.abs(run.trace.phat - ref.phat)[late].max() < ESTIMATE_TOL
    assert run.trace.xi_power[late].max() < 1.0
