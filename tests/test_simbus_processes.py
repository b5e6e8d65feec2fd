"""The simulated bus hosted by the simulator, the nodes in processes of their own
(bus_sim/simnet/, bus_sim/runners/simbus_processes.py): in lockstep the log's frames (ids,
payloads, timestamps, order) and the wire's per-tick records equal the in-process ``-i simbus``
run's; wire faults act on the node processes' frames; a python-can program joins the hosted
wire through the ``simbus`` interface and an ``ipc://`` channel; bad channels are one line.
On the host's wall clock (``--processes --realtime -i simbus``, ``sim --realtime -i simbus``
with ``node --realtime``): Case 1 within the paper's bounds with its load per second in the
summary and on ``/sim/bus/wall``, an overloaded hosted wire with late frames, wire_error's
retransmissions; real-time assertions are properties that hold on a loaded machine."""

from __future__ import annotations

import subprocess
import sys
import threading

import can
import pytest
from scenario_files import shortened

from bus_sim.cli import main
from bus_sim.core.realtime import RealtimeOptions
from bus_sim.logs.log_trace import load_run
from bus_sim.logs.runlog import BUS_TOPIC, BUS_WALL_TOPIC
from bus_sim.mcaplog import iter_json
from bus_sim.runners import run
from bus_sim.simbus import Medium, SimBus
from bus_sim.simnet import MediumHost, RemoteSimBus
from dbc.errors import BusError
from hil_scenarios.loader import load_scenario, loads_scenario

# node processes: timing-sensitive, run alone
pytestmark = pytest.mark.wallclock
BESS_HIL = [sys.executable, "-m", "bus_sim"]


def _frames(path) -> list[tuple]:
    return [
        (m.arbitration_id, bytes(m.data), m.timestamp, m.is_rx, m.channel)
        for m in load_run(str(path), True).frames
    ]


def _bus_records(path) -> list[dict]:
    return [rec for _, _, rec in iter_json(str(path), BUS_TOPIC)]


def _both(scenario, tmp_path):
    procs = run(scenario, str(tmp_path / "proc.mcap"), interface="simbus", processes=True)
    inproc = run(scenario, str(tmp_path / "inproc.mcap"), interface="simbus")
    return procs, inproc


def test_case1_node_processes_on_the_hosted_wire_equal_in_process(tmp_path):
    """0.5 h of Case 1 (181 ticks); the 2 h cuts of Case 1 and Case 4: docs/simbus.md."""
    sc = load_scenario(str(shortened("case1", tmp_path, 0.5)))
    procs, inproc = _both(sc, tmp_path)
    a, b = _frames(tmp_path / "proc.mcap"), _frames(tmp_path / "inproc.mcap")
    assert len(b) > 100 * sc.n
    assert a == b  # ids, payloads, timestamps, direction, order
    assert _bus_records(tmp_path / "proc.mcap") == _bus_records(tmp_path / "inproc.mcap")
    assert procs.processes and procs.early_exits == {} and procs.result.timeouts == 0
    # the wire's figures: frames, bits, load, late, errors, every controller's counters
    assert procs.bus[0].to_dict() == inproc.bus[0].to_dict()
    assert sorted(procs.result.node_drops) == list(sc.node_ids)  # the nodes' reports merged


def test_the_equality_check_sees_a_different_run(tmp_path):
    """The comparison above fails on a broken input: the same cut at another bitrate moves
    every timestamp."""
    path = shortened("case1", tmp_path, 0.1)
    sc = load_scenario(str(path))
    other = loads_scenario(path.read_text().replace("bitrate = 500000", "bitrate = 250000"),
                           str(path), base_dir=path.parent)  # fmt: skip
    run(sc, str(tmp_path / "proc.mcap"), interface="simbus", processes=True)
    run(other, str(tmp_path / "inproc.mcap"), interface="simbus")
    a, b = _frames(tmp_path / "proc.mcap"), _frames(tmp_path / "inproc.mcap")
    assert [f[:2] for f in a] == [f[:2] for f in b]  # the same frames ...
    assert a != b  # ... on another wire


def test_wire_error_acts_on_the_node_processes_frames(tmp_path):
    path = shortened("case1", tmp_path, 0.3)
    text = path.read_text() + (
        '\n[[faults]]\nkind = "wire_error"\nnode = 2\nt_start_h = 0.0\nrate = 0.1\nseed = 3\n'
    )
    sc = loads_scenario(text, str(path), base_dir=path.parent)
    procs, inproc = _both(sc, tmp_path)
    stats = procs.bus[0].stats
    assert stats.error_frames > 0 and stats.retransmissions == stats.error_frames
    assert stats.error_frames == inproc.bus[0].stats.error_frames
    ctrl = {c.name: c for c in stats.controllers}
    assert ctrl["node2"].tx_errors > 0 and ctrl["node1"].tx_errors == 0
    assert _frames(tmp_path / "proc.mcap") == _frames(tmp_path / "inproc.mcap")


def test_a_python_can_program_joins_the_hosted_wire(tmp_path):
    """can.Bus(interface="simbus", channel="ipc://...") is a controller of its own on the
    host's medium: arbitration order, the wire's timestamps, filters on the wire, and its
    answers to a frame it answers join the same slot (the barrier)."""
    endpoint = f"ipc://{tmp_path}/wire"
    medium = Medium("bess0", bitrate=500_000)
    with MediumHost(endpoint, medium) as host:
        local = SimBus("bess0", medium=medium, receive_own_messages=True, name="local")
        got: list[can.Message] = []
        local.set_listener(got.append)
        host.start()  # the host's thread welcomes it
        remote = can.Bus(interface="simbus", channel=endpoint, answers=[0x080], name="r",
                         can_filters=[{"can_id": 0x080, "can_mask": 0x7FF}])  # fmt: skip
        assert isinstance(remote, RemoteSimBus)
        host.stop()  # this thread drives the wire and serves the client from here on
        stop = threading.Event()

        def answer() -> None:  # answers each Sync with 0x181, as a node does
            while not stop.is_set():
                msg = remote.recv(0.05)
                if msg is not None and msg.arbitration_id == 0x080:
                    remote.send(can.Message(arbitration_id=0x181, data=b"\x01",
                                            is_extended_id=False))  # fmt: skip

        worker = threading.Thread(target=answer)
        worker.start()
        try:
            local.send(can.Message(arbitration_id=0x300, data=b"\x00", is_extended_id=False))
            local.send(can.Message(arbitration_id=0x080, data=b"\x07", is_extended_id=False))
            medium.run_until(0.1)
        finally:
            stop.set()
            worker.join()
            remote.shutdown()
            local.shutdown()
        # the Sync first (lower id), its answer in the same slot, before the 0x300 frame
        assert [m.arbitration_id for m in got] == [0x080, 0x181, 0x300]
        assert got[0].timestamp < got[1].timestamp < got[2].timestamp < 0.1
        assert host.timeouts == 0 and remote.acks == 1


def test_bad_channels_are_one_line(tmp_path):
    sc = load_scenario(str(shortened("case1", tmp_path, 0.05)))
    with pytest.raises(BusError, match="give -c ipc://PATH or tcp://HOST:PORT"):
        run(sc, str(tmp_path / "x.mcap"), interface="simbus", processes=True, channel="bess0")
    with pytest.raises(can.CanInitializationError, match="no simulated bus answered"):
        can.Bus(interface="simbus", channel=f"ipc://{tmp_path}/none", ready_timeout=0.2)
    with pytest.raises(can.CanInitializationError, match="tcp://HOST:PORT"):
        can.Bus(interface="simbus", channel="tcp://127.0.0.1:x")
    node = subprocess.run(
        [*BESS_HIL, "node", "--node-id", "1", str(tmp_path / "case1_0.05h.toml"),
         "-i", "simbus", "-c", "bess0"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert node.returncode == 2, node.stderr
    lines = node.stderr.strip().splitlines()
    assert len(lines) == 1 and "give -c ipc://PATH or tcp://HOST:PORT" in lines[0]
    assert "Traceback" not in node.stderr


def test_sim_hosts_the_wire_for_nodes_started_by_hand(tmp_path):
    """bess-hil sim -i simbus -c ENDPOINT and bess-hil node -i simbus -c ENDPOINT: the log
    equals the in-process run's."""
    path = shortened("case1", tmp_path, 0.1)
    endpoint = f"ipc://{tmp_path}/bess0"
    log = tmp_path / "sim.mcap"
    sim = subprocess.Popen(
        [*BESS_HIL, "sim", str(path), "-o", str(log), "-q", "-i", "simbus", "-c", endpoint],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    nodes = [
        subprocess.Popen(
            [
                *BESS_HIL,
                "node",
                "--node-id",
                str(nid),
                str(path),
                "-i",
                "simbus",
                "-c",
                endpoint,
                "--bus-kwargs",
                "ready_timeout=30",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for nid in (1, 2, 3, 4)
    ]
    try:
        out, err = sim.communicate(timeout=60)
        assert sim.returncode == 0, err
        for proc in nodes:
            _, nerr = proc.communicate(timeout=30)
            assert proc.returncode == 0, nerr
    finally:
        for proc in [sim, *nodes]:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    run(load_scenario(str(path)), str(tmp_path / "inproc.mcap"), interface="simbus")
    assert _frames(log) == _frames(tmp_path / "inproc.mcap")


# ---------------------------------------------------------------- the hosted wire in real time
def _wall_records(path) -> list[dict]:
    return [rec for _, _, rec in iter_json(str(path), BUS_WALL_TOPIC)]


def test_case1_node_processes_on_the_hosted_wire_in_real_time(tmp_path, capsys):
    """run --processes --realtime -i simbus: the funnel held, live load per second in the
    summary and on /sim/bus/wall (0.1 h at 100 ms ticks: 37 ticks, 3.7 s of wall time)."""
    log = tmp_path / "rt.mcap"
    path = shortened("case1", tmp_path, 0.1)
    code = main(["run", str(path), "--processes", "--realtime", "-i", "simbus", "--cycle-ms",
                 "100", "-q", "-o", str(log)])  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0, out
    assert "4 node processes, real time, on simbus bess0" in out
    assert "funnel held (violations)     yes (0)" in out
    assert "all within paper bounds" in out
    line = next(x for x in out.splitlines() if x.startswith("simulated bus bess0 at 500 kbit/s"))
    assert "on the wall clock, 100 ms ticks: load per second mean" in line
    assert "WARNING: bus overloaded" not in out
    windows = _wall_records(log)
    assert len(windows) >= 2, windows
    assert [w["window"] for w in windows] == list(range(len(windows)))
    # case1 offers about 3.7 % of 500 kbit/s at 100 ms ticks
    assert all(0.01 < w["load"] < 0.2 and w["late"] == 0 for w in windows), windows
    nodes = [x for x in out.splitlines() if x.startswith("node ") and "exited" in x]
    assert not nodes, nodes


def test_an_overloaded_hosted_bus_in_real_time_has_late_frames(tmp_path):
    """Case 1 at 125 kbit/s and 10 ms ticks offers about 150 % of the wire; the node
    processes' frames wait for it as the in-process run's do (tests/test_simbus_realtime.py)."""
    path = shortened("case1", tmp_path, 1.0)
    path.write_text(path.read_text().replace("bitrate = 500000", "bitrate = 125000"))
    scenario = load_scenario(str(path))
    assert scenario.timing.bitrate == 125_000
    opts = RealtimeOptions.make(scenario, cycle_ms=10)
    done = run(scenario, str(tmp_path / "o.mcap"), realtime=opts, interface="simbus",
               processes=True)  # fmt: skip
    assert done.processes and done.realtime is not None
    report = done.bus[0]
    stats = report.stats
    assert stats.late_frames > 0 and stats.max_lateness_s > 0
    assert stats.slots and max(s.load for s in stats.slots) > 0.9
    assert all(s.load <= 1.0 + 1e-9 for s in stats.slots)
    assert report.overloaded_seconds > 0
    assert report.driver is not None and report.driver.cpu_s > 0
    sent = {c.name: c.tx_frames for c in stats.controllers}
    assert all(sent[f"node{n}"] > 0 for n in scenario.node_ids), sent  # the processes' frames
    windows = _wall_records(tmp_path / "o.mcap")
    assert windows and sum(w["late"] for w in windows) > 0


def test_sim_hosts_the_wire_in_real_time_with_wire_errors(tmp_path):
    """bess-hil sim --realtime -i simbus -c ENDPOINT and bess-hil node --realtime -i simbus:
    a wire_error row at node 2 destroys node 2's frames on the hosted wire (retransmitted)."""
    path = shortened("case1", tmp_path, 0.1)
    path.write_text(path.read_text() + (
        '\n[[faults]]\nkind = "wire_error"\nnode = 2\nt_start_h = 0.0\nrate = 0.2\nseed = 3\n'
    ))  # fmt: skip
    endpoint = f"ipc://{tmp_path}/bess0"
    log = tmp_path / "sim.mcap"
    rt = ["--realtime", "--cycle-ms", "100"]
    sim = subprocess.Popen(
        [*BESS_HIL, "sim", str(path), "-o", str(log), "-q", "-i", "simbus", "-c", endpoint, *rt],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    nodes = [
        subprocess.Popen(
            [
                *BESS_HIL,
                "node",
                "--node-id",
                str(nid),
                str(path),
                "-i",
                "simbus",
                "-c",
                endpoint,
                "--bus-kwargs",
                "ready_timeout=30",
                *rt,
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for nid in (1, 2, 3, 4)
    ]
    try:
        out, err = sim.communicate(timeout=60)
        assert sim.returncode == 0, err
        for proc in nodes:
            _, nerr = proc.communicate(timeout=30)
            assert proc.returncode == 0, nerr
            assert "run ended at tick 36" in nerr, nerr
    finally:
        for proc in [sim, *nodes]:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    line = next(x for x in out.splitlines() if x.startswith("simulated bus bess0 at 500 kbit/s"))
    assert "on the wall clock, 100 ms ticks" in line
    errors = next(x for x in out.splitlines() if "CAN errors: error frames" in x)
    count = int(errors.split("error frames ")[1].split(",")[0])
    assert count > 0 and f"retransmissions {count}," in errors, errors
    windows = _wall_records(log)
    assert windows and windows[-1]["retransmissions"] > 0
