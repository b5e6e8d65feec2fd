"""Real-time mode: Case 1 with every node on its own 10 ms timer, x1000 (4 h in 14.4 s wall:
the funnel settles at 3.55 h, so the last 0.45 h is judged against the steady-state bounds).

In-process on the python-can virtual bus. A real-time run is not deterministic; what must
hold is the funnel (metrics from the log) and the timing figures being reported per node.
"""

from __future__ import annotations

import math

import pytest
from scenario_files import shortened

from bms_node.realtime_agent import TimerStats, percentiles_ms
from bus_sim.analysis.realtime_metrics import realtime_metrics
from bus_sim.cli import main
from bus_sim.core.liveness import HEARTBEAT_LOSS
from bus_sim.core.realtime import RealtimeOptions, dbc_cycle_ms
from bus_sim.mcaplog import iter_json
from bus_sim.runners import run_realtime_inprocess
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario

# wall-clock timing (real time, node processes): run alone, not beside other tests
pytestmark = pytest.mark.wallclock


def test_percentiles_and_timer_stats():
    assert percentiles_ms([]) == {"p50": math.nan, "p99": math.nan, "max": math.nan} or all(
        math.isnan(v) for v in percentiles_ms([]).values()
    )
    p = percentiles_ms([i / 1000 for i in range(1, 101)])
    assert p == {"p50": 50.0, "p99": 99.0, "max": 100.0}
    stats = TimerStats(0.01, intervals=[0.010, 0.012, 0.009])
    assert stats.jitter()["max"] == pytest.approx(2.0)


def test_options_from_the_dbc_and_the_scenario():
    scenario = load_scenario(shipped("case1"))
    assert dbc_cycle_ms() == 100.0
    opts = RealtimeOptions.make(scenario)
    assert opts.cycle_s == 0.1 and opts.time_scale == pytest.approx(100.0)
    opts = RealtimeOptions.make(scenario, cycle_ms=10)
    assert opts.time_scale == pytest.approx(1000.0) and opts.tick_wall_s(scenario) == 0.01
    assert "--realtime" in opts.node_args()


def test_run_cli_refuses_a_bad_time_scale(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:  # an argparse error (bus_sim/cli/argtypes.py)
        main(["run", str(shipped("case1")), "--realtime", "--time-scale", "0", "-q",
              "-o", str(tmp_path / "x.mcap")])  # fmt: skip
    assert exc.value.code == 2
    assert "argument --time-scale: 0 is outside (0, 1e+06]" in capsys.readouterr().err


def _stall_windows(path, resettle_h):
    """(start, end) of each detected stall: silent from t_silent_h, back at the rejoin."""
    events = [rec for _, _, rec in iter_json(path, "/sim/events")]
    windows = []
    for rec in events:
        if rec["kind"] == HEARTBEAT_LOSS:
            start = rec["detail"]["t_silent_h"]
            back = [
                r["t_h"]
                for r in events
                if r["kind"] == "node_rejoin" and r["node"] == rec["node"] and r["t_h"] >= start
            ]
            windows.append((start, (min(back) if back else math.inf) + resettle_h))
    return windows


def test_case1_in_real_time_holds_the_funnel_and_reports_jitter(tmp_path):
    scenario = load_scenario(shortened("case1", tmp_path, 4.0))
    opts = RealtimeOptions.make(scenario, cycle_ms=10)  # x1000: 1441 ticks in 14.4 s
    log = tmp_path / "rt.mcap"
    run = run_realtime_inprocess(scenario, str(log), opts)
    result, report = run.result, run.realtime
    assert result.ticks == scenario.timing.n_ticks + 1 and not result.interrupted
    assert result.wall_s < 25.0
    logged, metrics = realtime_metrics(str(log))
    report.set_max_xi_from_trace(logged.trace)
    print(report.format())
    assert logged.run_info["mode"] == "realtime"
    # stalls: a node silent for silence_ticks periods (detected), a node timer that skipped
    # ticks, or the simulator firing more than half a period late (a loaded machine)
    resettle = 1.0
    stalls = _stall_windows(str(log), resettle_h=resettle)
    dt = scenario.timing.period_h
    for rec in report.nodes.values():
        stalls += [((tick - gap) * dt, tick * dt + resettle) for tick, gap in rec.timer["stalls"]]
    if not stalls and report.sim_late == 0:
        # clean timing: the funnel must hold, as in lockstep
        assert metrics.funnel_held and metrics.violations == 0, metrics
        assert metrics.err_power <= metrics.bound_power and metrics.err_soc <= metrics.bound_soc
    else:
        # an escape may follow a stall (the stalled node resumes with a state its neighbours
        # have moved away from), and only that; a Diag's MaxXi is dated back over its
        # 10-tick interval, hence the margin
        print(f"{len(stalls)} stalls, {report.sim_late} late simulator firings")
        margin = 10 * dt
        for v in logged.trace.violations:
            assert any(a - margin <= v.t <= b for a, b in stalls), (v, stalls[:20])
    for nid, rec in report.nodes.items():
        assert rec.on_time + rec.late + rec.missed == scenario.timing.n_ticks + 1
        # (timing quality depends on the machine: only a majority of on-time replies is required)
        assert rec.on_time >= 0.5 * (scenario.timing.n_ticks + 1), (nid, rec)
        jitter = rec.timer["jitter_ms"]
        assert all(math.isfinite(v) for v in jitter.values()) and jitter["p50"] < 5.0
        assert rec.timer["steps"] >= 0.5 * scenario.timing.n_ticks
        assert rec.max_xi is not None
    assert "timer jitter p50/p99/max" in report.format()
