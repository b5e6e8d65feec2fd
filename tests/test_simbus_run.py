"""Lockstep on the simulated CAN bus (bus_sim/runners/simbus_lockstep.py): the paper's cases, equality with
python-can's virtual bus, byte-identical logs, overload, CAN errors and bus-off, rerun."""

from __future__ import annotations

import re

import pytest

from bus_sim.analysis.metrics import compute
from bus_sim.analysis.rerun import rerun_log
from bus_sim.logs.log_trace import load_run
from bus_sim.logs.runlog import BUS_TOPIC, TRUTH_TOPIC
from bus_sim.mcaplog import iter_json
from bus_sim.runners import run
from dbc.codec import get_codec
from dbc.errors import BessHilError, ScenarioError
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario, loads_scenario

CASES = ("case1", "case2", "case3", "case4")


def _short(name: str, hours: str = "1.0", **timing) -> object:
    """A shipped case cut to ``hours`` (a fault at 5 h moved to half of it)."""
    path = shipped(name)
    text = open(path).read().replace("duration_h = 10.0", f"duration_h = {hours}")
    text = text.replace("t_h = 5.0", f"t_h = {float(hours) / 2}")
    for key, value in timing.items():
        text = text.replace("[timing]\n", f"[timing]\n{key} = {value}\n", 1)
    return loads_scenario(text, str(path), base_dir=path.parent, name=name)


def _frames(path):
    return [(m.arbitration_id, bytes(m.data), m.is_rx) for m in load_run(path, True).frames]


# Cases 1, 3 and 4 on the simulated bus, whole runs against the paper's bounds and the
# reference runner: tests/test_bus_run.py
@pytest.mark.parametrize("name", ["case2"])
def test_paper_cases_within_bounds_on_simbus(name, tmp_path):
    log = tmp_path / f"{name}.mcap"
    result = run(load_scenario(shipped(name)), str(log), interface="simbus")
    assert result.result.timeouts == 0
    assert result.bus[0].stats.late_frames == 0 and not result.bus[0].stats.overloaded
    logged = load_run(str(log))
    metrics = compute(logged.trace, logged.scenario)
    assert all(metrics.within_bounds.values()), metrics.within_bounds


@pytest.mark.parametrize("name", CASES)
def test_simbus_equals_virtual(name, tmp_path):
    """Every frame (Est, Cmd, ... bytes) and their order per tick: the same on both buses."""
    sc = _short(name)
    run(sc, str(tmp_path / "sim.mcap"), interface="simbus")
    run(sc, str(tmp_path / "virt.mcap"), interface="virtual")
    sim, virt = _frames(tmp_path / "sim.mcap"), _frames(tmp_path / "virt.mcap")
    assert len(sim) > 100 * sc.n
    assert sim == virt


def test_two_runs_byte_identical(tmp_path):
    sc = _short("case4", "0.5")
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    run(sc, str(a), interface="simbus")
    run(sc, str(b), interface="simbus")
    assert a.read_bytes() == b.read_bytes()


def test_timestamps_are_bus_time_within_the_tick(tmp_path):
    sc = _short("case1", "0.1")
    log = tmp_path / "c1.mcap"
    res = run(sc, str(log), interface="simbus")
    frames = load_run(str(log), True).frames
    period = sc.timing.period_s
    for msg in frames:
        offset = msg.timestamp - round(msg.timestamp / period) * period
        assert 0 < offset < 0.1  # inside the tick's 100 ms slot
    stamps = [m.timestamp for m in frames]
    assert stamps == sorted(stamps)  # the wire's order, not re-sorted
    records = [rec for _, _, rec in iter_json(str(log), BUS_TOPIC)]
    assert len(records) == res.result.ticks
    assert all(0 < r["load"] < 0.1 for r in records)


def test_overload_127_nodes_at_250k(tmp_path):
    """One channel at 250 kbit/s cannot carry 127 nodes' traffic in 100 ms: offered load above
    100 % every tick, Est frames late, the lowest-priority Cmd frames (0x281..) starve, so the
    plant gets no set-points; at 1 Mbit/s everything fits."""
    sc = load_scenario(shipped("fleet127"))
    text = sc.text.replace("duration_h = 10.0", "duration_h = 0.1")
    slow = loads_scenario(re.sub(r"bitrate = \d+", "bitrate = 250000", text), name="fleet127")
    fast = loads_scenario(re.sub(r"bitrate = \d+", "bitrate = 1000000", text), name="fleet127")
    assert slow.timing.bitrate == 250_000 and fast.timing.bitrate == 1_000_000
    with pytest.warns(Warning, match="overloaded"):
        over = run(slow, str(tmp_path / "slow.mcap"), interface="simbus")
    fit = run(fast, str(tmp_path / "fast.mcap"), interface="simbus")
    stats = over.bus[0].stats
    assert over.bus[0].offered_mean > 1.0 and stats.load_worst == pytest.approx(1.0)
    est = {get_codec().frame_id("Est", nid) for nid in slow.node_ids}
    assert any(f.arbitration_id in est for f in stats.late_log)  # late Est frames
    assert over.result.timeouts > 0 and over.bus[0].overwritten > 0
    assert over.result.frame_counts["Cmd"] < fit.result.frame_counts["Cmd"]
    assert fit.bus[0].offered_worst < 1.0 and fit.bus[0].stats.late_frames == 0
    assert fit.result.timeouts == 0
    truth = [[r for _, _, r in iter_json(str(tmp_path / p), TRUTH_TOPIC)][-1]
             for p in ("slow.mcap", "fast.mcap")]  # fmt: skip
    assert truth[0]["power"] != truth[1]["power"]  # the plant ran on other set-points


def _with_fault(row: str, hours: str = "0.5"):
    path = shipped("case1")
    text = open(path).read().replace("duration_h = 10.0", f"duration_h = {hours}")
    return loads_scenario(text + "\n[[faults]]\n" + row, str(path), base_dir=path.parent)


def test_wire_error_retransmits(tmp_path):
    sc = _with_fault('kind = "wire_error"\nt_start_h = 0.0\nrate = 0.05\nseed = 3\n')
    res = run(sc, str(tmp_path / "err.mcap"), interface="simbus")
    stats = res.bus[0].stats
    assert stats.error_frames > 0
    assert stats.retransmissions == stats.error_frames  # each destroyed frame sent again
    assert stats.dropped == 0 and res.result.timeouts == 0
    clean = run(_short("case1", "0.5"), str(tmp_path / "clean.mcap"), interface="simbus")
    assert res.result.frames == clean.result.frames  # nothing lost above the CAN layer
    assert _frames(tmp_path / "err.mcap") == _frames(tmp_path / "clean.mcap")


def test_wire_error_bus_off(tmp_path):
    sc = _with_fault('kind = "wire_error"\nnode = 2\nt_start_h = 0.1\nrate = 0.9\nseed = 1\n')
    res = run(sc, str(tmp_path / "off.mcap"), interface="simbus")
    ctrl = {c.name: c for c in res.bus[0].stats.controllers}
    assert ctrl["node2"].bus_off_count >= 1
    assert all(ctrl[f"node{n}"].bus_off_count == 0 for n in (1, 3, 4))
    assert res.bus[0].stats.dropped > 0
    assert res.result.timeouts > 0  # node 2's set-points missed while it was bus-off


def test_wire_error_refused_without_simbus(tmp_path):
    sc = _with_fault('kind = "wire_error"\nt_start_h = 0.0\nrate = 0.1\n')
    with pytest.raises(
        BessHilError, match=r"faults\[0\] wire_error.*in-process lockstep on virtual"
    ):
        run(sc, str(tmp_path / "x.mcap"), interface="virtual")
    bad = _with_fault('kind = "wire_error"\nt_start_h = 0.0\nrate = 1.0\n')
    with pytest.raises(ScenarioError, match=r"faults\[0\]\.rate"):
        run(bad, str(tmp_path / "y.mcap"), interface="simbus")


def test_simbus_with_processes_in_real_time_refuses_bus_options(tmp_path):
    """Node processes on the hosted wire run in lockstep and in real time
    (tests/test_simbus_processes.py); python-can bus options are refused there as in-process:
    the simulated bus takes [timing] bitrate from the scenario."""
    from bus_sim.core.realtime import RealtimeOptions

    sc = _short("case1", "0.1")
    with pytest.raises(BessHilError, match=r"-i simbus: python-can bus options \(bitrate\)"):
        run(sc, str(tmp_path / "r.mcap"), interface="simbus", processes=True,
            realtime=RealtimeOptions(0.1, 100.0), bus_kwargs={"bitrate": 250000})  # fmt: skip


def test_rerun_exact_on_simbus_log(tmp_path):
    sc = _short("case3", "1.0")
    log = tmp_path / "c3.mcap"
    run(sc, str(log), interface="simbus")
    result = rerun_log(str(log))
    assert result.identical, result.difference
    assert result.ticks == sc.timing.n_ticks + 1


def test_cycle_ms_validated():
    text = open(shipped("case1")).read().replace("[timing]\n", "[timing]\ncycle_ms = 0\n", 1)
    with pytest.raises(ScenarioError, match="timing.cycle_ms"):
        loads_scenario(text)
    ok = loads_scenario(text.replace("cycle_ms = 0", "cycle_ms = 50"))
    assert ok.timing.cycle_ms == 50


def test_plant_channel_equals_one_channel(tmp_path):
    """Meas and Cmd on bess1: the estimates and set-points per tick and node are those of the
    one-channel run (and of the virtual bus), the log has both channels, rerun is exact."""
    one = _short("case1", "1.0")
    two = _short("case1", "1.0", plant_channel="true")
    assert two.timing.plant_channel and not one.timing.plant_channel
    a, b = tmp_path / "one.mcap", tmp_path / "two.mcap"
    run(one, str(a), interface="simbus")
    res = run(two, str(b), interface="simbus")
    assert [r.stats.channel for r in res.bus] == ["bess0", "bess1"]
    assert res.bus[1].stats.frames == 2 * 4 * (one.timing.n_ticks + 1)  # Meas + Cmd
    ta, tb = load_run(str(a)).trace, load_run(str(b)).trace
    for name in ("phat", "ehat", "power", "soc"):
        assert (getattr(ta, name) == getattr(tb, name)).all(), name
    channels = {m.channel for m in load_run(str(b), True).frames}
    assert channels == {"bess0", "bess1"}
    assert rerun_log(str(b)).identical


def test_plant_channel_relieves_127_nodes_at_500k(tmp_path):
    sc = load_scenario(shipped("fleet127"))
    text = sc.text.replace("duration_h = 10.0", "duration_h = 0.1")
    text = re.sub(r"bitrate = \d+", "bitrate = 500000", text)  # shipped: 1 Mbit/s, it fits
    one = loads_scenario(text, name="fleet127")
    two = loads_scenario(text.replace("[timing]\n", "[timing]\nplant_channel = true\n"))
    with pytest.warns(Warning, match="overloaded"):
        a = run(one, str(tmp_path / "one.mcap"), interface="simbus")
    b = run(two, str(tmp_path / "two.mcap"), interface="simbus")
    assert a.bus[0].offered_worst > 1.0  # the Diag / Heartbeat ticks do not fit
    assert all(r.offered_worst < 1.0 for r in b.bus)
    assert b.bus[1].stats.late_frames == 0 and b.result.timeouts == 0
