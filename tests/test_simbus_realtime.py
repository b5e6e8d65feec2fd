"""The simulated CAN bus on the wall clock (bus_sim/simbus/wallclock.py, -i simbus --realtime).

The medium's thread delivers a frame when its EOF has ended on the wall clock, frames waiting
together go out lowest identifier first, a newer frame of the same identifier replaces one
still waiting, error frames and bus-off work as in lockstep, and the load is recorded per
second of wall time. Then whole runs (short cuts, 20 ms cycles): case1 on the new default of
``run --realtime``, case4 at 125 kbit/s (overloaded: late frames, load near 100 %), and a
``wire_error`` row (retransmissions counted). Real-time assertions are properties that hold on
a loaded machine, not tight timings.
"""

from __future__ import annotations

import time

import can
import pytest
from scenario_files import shortened

from bus_sim.cli import main
from bus_sim.core.realtime import RealtimeOptions
from bus_sim.logs.runlog import BUS_WALL_TOPIC
from bus_sim.mcaplog import iter_json
from bus_sim.runners import run
from bus_sim.simbus import ErrorState, Medium, SimBus
from hil_scenarios.loader import load_scenario

pytestmark = pytest.mark.wallclock


def _std(can_id: int, data: bytes = b"\x00" * 8) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def _on_the_wire(m: Medium) -> None:
    deadline = time.time() + 2.0
    while m.in_flight_until is None and time.time() < deadline:
        time.sleep(1e-4)
    assert m.in_flight_until is not None


def test_a_frame_arrives_when_its_last_bit_has_left_the_wire():
    m = Medium("w", clock="wall", bitrate=125_000)
    with SimBus("w", medium=m) as tx, SimBus("w", medium=m) as rx:
        sent = time.time()
        tx.send(_std(0x123))
        msg = rx.recv(2.0)
        got = time.time()
        assert msg is not None and msg.arbitration_id == 0x123
        # its timestamp is the end of its EOF: at least its wire time after the send
        assert msg.timestamp >= sent + m.wire_time(msg) - m.wire_time(msg) * 3 / 111 - 1e-6
        assert got >= msg.timestamp  # delivered no earlier than that, on the wall clock
        assert m.driver is not None and m.driver.is_alive()
    assert not m.driver.is_alive()  # the last bus left: the thread ended


def test_frames_waiting_together_go_lowest_identifier_first():
    m = Medium("w", clock="wall", bitrate=125_000)
    with SimBus("w", medium=m) as a, SimBus("w", medium=m) as b, SimBus("w", medium=m) as rx:
        a.send(_std(0x400))  # on an idle wire: it starts when the medium's thread looks
        _on_the_wire(m)
        for can_id in (0x300, 0x100, 0x200):
            b.send(_std(can_id))
        got = [rx.recv(2.0) for _ in range(4)]
    assert [g.arbitration_id for g in got] == [0x400, 0x100, 0x200, 0x300]
    stamps = [g.timestamp for g in got]
    gaps = [t1 - t0 for t0, t1 in zip(stamps, stamps[1:])]
    wire = m.wire_time(got[1])
    assert all(gap >= wire * 0.99 for gap in gaps)  # back to back: no two on the wire at once


def test_a_newer_frame_replaces_one_still_waiting():
    m = Medium("w", clock="wall", bitrate=125_000)
    with SimBus("w", medium=m) as a, SimBus("w", medium=m) as b, SimBus("w", medium=m) as rx:
        a.send(_std(0x050))  # keeps the wire busy
        _on_the_wire(m)
        b.send(_std(0x181, b"\x01"))
        b.send(_std(0x181, b"\x02"))  # the buffer of 0x181 takes the newer frame
        got = [rx.recv(2.0) for _ in range(2)]
        assert rx.recv(0.05) is None
    assert [(g.arbitration_id, bytes(g.data)) for g in got] == [(0x050, bytes(8)), (0x181, b"\x02")]
    assert m.replaced == 1


def test_error_frames_retransmission_and_bus_off_on_the_wall_clock():
    m = Medium("w", clock="wall", bitrate=500_000)
    with (
        SimBus("w", medium=m) as tx,
        SimBus("w", medium=m, receive_error_frames=True) as rx,
    ):
        m.corrupt(lambda msg: msg.arbitration_id == 0x123, times=3)
        tx.send(_std(0x123))
        got = [rx.recv(2.0) for _ in range(4)]
        assert [g.is_error_frame for g in got] == [True, True, True, False]
        assert m.stats.error_frames == 3 and m.stats.retransmissions == 3
        assert tx.controller.tec == 3 * 8 - 1
        m.corrupt(lambda msg: msg.arbitration_id == 0x124)  # every attempt: bus-off
        tx.send(_std(0x124))
        deadline = time.time() + 5.0
        while tx.error_state is not ErrorState.BUS_OFF and time.time() < deadline:
            time.sleep(0.005)
        assert tx.controller.bus_off_count == 1 and m.stats.dropped == 1


def test_load_per_second_and_late_frames_against_the_ticks():
    m = Medium("w", clock="wall", bitrate=125_000)
    with SimBus("w", medium=m) as tx, SimBus("w", medium=m) as rx:
        origin = time.time()
        m.set_schedule(origin, 0.005)  # 5 ms ticks: 10 frames (9.4 ms of wire) cannot fit
        for i in range(10):
            tx.send(_std(0x100 + i))
        while time.time() < origin + 1.05:
            rx.recv(0.1)
        tx.send(_std(0x200))  # a frame in the second window closes the first one
        rx.recv(1.0)
        time.sleep(0.01)
        assert m.stats.late_frames > 0 and m.stats.late_frames < 10
        first = m.stats.slots[0]
        assert first.frames == 10 and first.late == m.stats.late_frames
        assert first.load == pytest.approx(10 * m.wire_time(_std(0x100)), rel=0.02)
    with pytest.raises(ValueError, match="set_schedule"):
        Medium("l").set_schedule(0.0, 0.01)


def _case(tmp_path, name: str, hours: float, edit=None) -> str:
    path = shortened(name, tmp_path, hours)
    if edit is not None:
        path.write_text(edit(path.read_text(encoding="utf-8")), encoding="utf-8")
    return str(path)


def test_case1_in_real_time_on_the_simulated_bus_by_default(tmp_path, capsys):
    """`run --realtime` without -i: the simulated bus, its load per second in the summary
    and in the log."""
    log = tmp_path / "rt.mcap"
    code = main(["run", _case(tmp_path, "case1", 0.3), "--realtime", "--cycle-ms", "20", "-q",
                 "-o", str(log)])  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0, out
    assert "node threads, real time, on simbus bess0" in out
    line = next(x for x in out.splitlines() if x.startswith("simulated bus bess0 at 500 kbit/s"))
    assert "on the wall clock, 20 ms ticks: load per second mean" in line
    assert "WARNING: bus overloaded" not in out
    windows = [rec for _, _, rec in iter_json(str(log), BUS_WALL_TOPIC)]
    assert windows, "no /sim/bus/wall records"
    # case1 offers about 16 % of 500 kbit/s at 20 ms ticks; a loaded machine may fire late
    assert all(0.03 < w["load"] < 0.4 for w in windows), windows
    assert [w["window"] for w in windows] == list(range(len(windows)))
    assert all(w["late"] == 0 and w["backlog"] == 0 for w in windows)


def test_an_overloaded_bus_in_real_time_has_late_frames_and_a_full_wire(tmp_path):
    """case4 (12 nodes) at 125 kbit/s offers about 170 % of the wire at 20 ms ticks."""
    path = _case(
        tmp_path, "case4", 0.3, lambda t: t.replace("bitrate = 500000", "bitrate = 125000")
    )
    scenario = load_scenario(path)
    assert scenario.timing.bitrate == 125_000
    opts = RealtimeOptions.make(scenario, cycle_ms=20)
    done = run(scenario, str(tmp_path / "o.mcap"), realtime=opts, interface="simbus")
    report = done.bus[0]
    stats = report.stats
    assert stats.late_frames > 0 and stats.max_lateness_s > 0
    assert stats.slots and max(s.load for s in stats.slots) > 0.9
    assert all(s.load <= 1.0 + 1e-9 for s in stats.slots)
    assert report.overloaded_seconds > 0
    assert done.bus[0].driver is not None and done.bus[0].driver.cpu_s > 0


def test_wire_error_in_real_time_counts_retransmissions(tmp_path):
    row = '\n[[faults]]\nkind = "wire_error"\nt_start_h = 0.0\nrate = 0.05\nseed = 3\n'
    scenario = load_scenario(_case(tmp_path, "case1", 0.2, lambda t: t + row))
    opts = RealtimeOptions.make(scenario, cycle_ms=20)
    log = tmp_path / "w.mcap"
    done = run(scenario, str(log), realtime=opts, interface="simbus")
    stats = done.bus[0].stats
    assert stats.error_frames > 0
    # one transmitter per destroyed attempt (no collisions, nobody bus-off): each retried once
    assert stats.retransmissions == stats.error_frames
    assert stats.collisions == 0 and not any(c.bus_off_count for c in stats.controllers)
    totals = [rec["retransmissions"] for _, _, rec in iter_json(str(log), BUS_WALL_TOPIC)]
    assert totals and totals == sorted(totals)
