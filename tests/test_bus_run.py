"""CAN in the loop on the simulated bus (python-can's virtual bus gives the same frames,
tests/test_simbus_run.py::test_simbus_equals_virtual): Cases 1, 3, 4 from the MCAP log alone;
Case 2 on the simulated bus: tests/test_simbus_run.py.

Parity with the fixed-step reference runner (same information pattern, no CAN). Every value
crossing the bus (SoC, Load, estimates, set-points) is rounded to its DBC grid q = 1e-5, an
error of at most q/2 per value and per tick; lockstep runs are deterministic, so each deviation
below is one exact figure per case. Measured max |bus - reference| over the live nodes (q =
1e-5; Case 1 / Case 3 / Case 4 on simbus; the step-load run of the last test):

==============================  ======================================  =========
quantity                        measured                                tolerance
==============================  ======================================  =========
Phat, whole run                 2.3e-5 / 2.3e-5 / 2.9e-5; step 2.1e-5   6e-5 (6 q)
SoC, supply window              1.9e-5 / 3.1e-5 / 2.4e-5                7e-5 (7 q)
Ehat, supply window             3.3e-5 / 3.9e-5 / 3.7e-5                8e-5 (8 q)
P_i set-points, supply window   4.3e-5 / 5.1e-5 / 8.3e-5                1.6e-4 (16 q)
SoC, whole run                  9.1e-5 / 1.7e-4 / 1.5e-4                3.5e-4 (35 q)
Ehat, whole run                 8.1e-5 / 1.7e-4 / 1.7e-4                3.5e-4 (35 q)
max |xi| per channel (Diag)     2.3e-5, 1.7e-4 / same / 2.3e-5, 2.9e-4  5e-4 (half a Diag step)
a2 reach time, per node         4.7e-4 / 1.8e-3 / 5.6e-4 h              one tick (2.8e-3 h)
==============================  ======================================  =========

Each tolerance is about twice the largest measured figure, rounded up to whole q: the
deviation is the quantisation carried through the loop, not an arbitrary slack, so a change
that moves the bus run off the reference by a few q fails. The supply window is the metrics'
one (settled or not, up to SUPPLY_MARGIN_H = 15 min before the first BESS reaches a2): in the
last minutes before a2 every allocation denominator (Ehat_i - a2) tends to 0, the set-points
become ill-conditioned in the estimates and the bus run's P_i differ from the reference's by up
to 6.0e-3 / 0.11 / 3.7e-2 1/h (not compared: not "the signal resolution"); the SoC inherits
that over the last ticks (whole-run figures), and so do the reach times (up to 0.66 tick).
"""

from __future__ import annotations

import json

import cantools
import numpy as np
import pytest

from bms_node.graph import diameter
from bus_sim.analysis.metrics import SUPPLY_MARGIN_H, compute, format_table
from bus_sim.logs.log_trace import load_run
from bus_sim.mcaplog import McapReader, iter_json
from bus_sim.reference.runner import simulate
from bus_sim.runners import run as run_scenario
from bus_sim.runners import run_in_loop
from dbc import dbc_path
from dbc.codec import SIGNALS, get_codec
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario

Q = 1e-5  # the DBC grid of SoC, Load, the estimates and the set-points
PHAT_TOL = 6 * Q
SOC_WINDOW_TOL = 7 * Q
EHAT_WINDOW_TOL = 8 * Q
POWER_WINDOW_TOL = 16 * Q
SOC_TOL = 35 * Q  # whole run, the last minutes before a2 included
EHAT_TOL = 35 * Q
XI_TOL = 5e-4  # Diag.MaxXi* is on a 1e-3 grid


@pytest.fixture(scope="module")
def case1_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("bus") / "case1.mcap"
    done = run_scenario(load_scenario(shipped("case1")), str(path), interface="simbus")
    _assert_on_time(done)
    return path, done.result


def _assert_on_time(done) -> None:
    """No Cmd waited for, no frame late on the simulated bus, no slot overloaded."""
    assert done.result.timeouts == 0
    assert done.bus[0].stats.late_frames == 0 and not done.bus[0].stats.overloaded


def _assert_properties(m, live_diameter, rho_inf):
    assert m.funnel_held and m.violations == 0, m
    assert m.bound_power == pytest.approx(live_diameter * rho_inf / 2)
    assert m.err_power <= m.bound_power and m.err_soc <= m.bound_soc
    assert m.reach_spread_min <= 1.0
    assert m.mismatch <= m.bound_mismatch


def deviations(trace, ref, scenario) -> dict[str, float]:
    """Max |bus - reference| of each compared quantity over the live nodes."""
    assert trace.t.shape == ref.t.shape
    assert (trace.alive == ref.alive).all()
    live = ref.alive  # a lost node's estimates are not compared
    m_ref = compute(ref, scenario)
    window = (ref.t <= min(m_ref.reach_times_h) - SUPPLY_MARGIN_H)[:, None] & live

    def dev(name, where):
        return float(np.abs(getattr(trace, name) - getattr(ref, name))[where].max())

    m = compute(trace, scenario)
    return {
        "phat": dev("phat", live),
        "soc_window": dev("soc", window),
        "ehat_window": dev("ehat", window),
        "power_window": dev("power", window),
        "soc": dev("soc", live),
        "ehat": dev("ehat", live),
        "max_xi_power": abs(m.max_xi_power - m_ref.max_xi_power),
        "max_xi_soc": abs(m.max_xi_soc - m_ref.max_xi_soc),
        "reach_h": float(np.max(np.abs(np.subtract(m.reach_times_h, m_ref.reach_times_h)))),
    }


TOLERANCES = {
    "phat": PHAT_TOL,
    "soc_window": SOC_WINDOW_TOL,
    "ehat_window": EHAT_WINDOW_TOL,
    "power_window": POWER_WINDOW_TOL,
    "soc": SOC_TOL,
    "ehat": EHAT_TOL,
    "max_xi_power": XI_TOL,
    "max_xi_soc": XI_TOL,
    "reach_h": None,  # one tick of the scenario
}


def _assert_parity(trace, ref, scenario):
    devs = deviations(trace, ref, scenario)
    print("bus - reference, max |deviation|:", {k: f"{v:.3g}" for k, v in devs.items()})
    tol = dict(TOLERANCES, reach_h=scenario.timing.period_h)
    over = {k: (f"{v:.3g}", tol[k]) for k, v in devs.items() if not v < tol[k]}
    assert not over, f"deviation (measured, tolerance) beyond the tolerance: {over}"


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
    _assert_parity(run.trace, ref, sc)


def test_case1_bus_max_xi_per_channel_matches_the_reference(case1_log):
    """The Diag frames carry max |xi| per channel: the bus run's figures are the reference's
    (0.452 power, 0.968 SoC), not one value counted against both channels."""
    path, _ = case1_log
    run = load_run(str(path))
    m = compute(run.trace, run.scenario)
    ref = compute(simulate(run.scenario), run.scenario)
    assert ref.max_xi_power == pytest.approx(0.452, abs=5e-4)
    assert ref.max_xi_soc == pytest.approx(0.968, abs=5e-4)
    # measured: 2.3e-5 (power), 1.7e-4 (SoC); the Diag frames carry them on a 1e-3 grid
    print(
        "max |xi| bus - reference:",
        m.max_xi_power - ref.max_xi_power,
        m.max_xi_soc - ref.max_xi_soc,
    )
    assert abs(m.max_xi_power - ref.max_xi_power) < XI_TOL, (m.max_xi_power, ref.max_xi_power)
    assert abs(m.max_xi_soc - ref.max_xi_soc) < XI_TOL, (m.max_xi_soc, ref.max_xi_soc)
    # the nodes' own reports, as the log holds them, per node
    assert set(run.diagnostics) == set(run.scenario.node_ids)
    for diag in run.diagnostics.values():
        assert diag["FunnelViolations"] == 0 and diag["DroppedFrames"] == 0
        assert diag["Neighbours"] == 2  # a ring of 4


def test_case3_through_the_bus(tmp_path):
    sc = load_scenario(shipped("case3"))
    path = tmp_path / "case3.mcap"
    _assert_on_time(run_scenario(sc, str(path), interface="simbus"))
    run = load_run(str(path))
    m = compute(run.trace, run.scenario)
    print(format_table([m]))
    remaining = [i for i in sc.node_ids if i != 3]
    edges = [(a, b) for a, b in sc.edges if 3 not in (a, b)]
    _assert_properties(m, diameter(remaining, edges), sc.estimator.power.rho_inf)
    assert len(m.reach_times_h) == 3
    events = [rec for _, _, rec in iter_json(str(path), "/sim/events")]
    assert events and events[0]["kind"] == "node_loss" and events[0]["node"] == 3
    _assert_parity(run.trace, simulate(sc, "fixed"), sc)


def test_case4_through_the_bus(tmp_path):
    sc = load_scenario(shipped("case4"))
    path = tmp_path / "case4.mcap"
    _assert_on_time(run_scenario(sc, str(path), interface="simbus"))
    run = load_run(str(path))
    m = compute(run.trace, run.scenario)
    print(format_table([m]))
    _assert_properties(m, diameter(sc.node_ids, sc.edges), sc.estimator.power.rho_inf)
    assert len(m.reach_times_h) == 12
    _assert_parity(run.trace, simulate(sc, "fixed"), sc)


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


# Two runs, the same frames: tests/test_default_channel.py (the whole of Case 1, byte for byte)
# and tests/test_lockstep_golden.py (every record, against recorded digests).


def test_reopened_funnel_on_the_bus_matches_the_reference(tmp_path):
    from test_reference_cases import _step_load_scenario

    sc = _step_load_scenario("reopen", duration_h=6.0)
    path = tmp_path / "step.mcap"
    run_in_loop(sc, str(path))
    run = load_run(str(path))
    ref = simulate(sc, "fixed")
    # the step puts |xi| at ~20 for a moment; then both re-open the same funnels
    late = ref.t > 5.6
    dev = np.abs(run.trace.phat - ref.phat)[late].max()
    print(f"step load: Phat bus - reference after 5.6 h: {dev:.3g}")  # measured 1.7e-5
    assert dev < PHAT_TOL
    assert run.trace.xi_power[late].max() < 1.0
