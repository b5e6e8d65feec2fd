"""CANopen NMT (CiA 301) of a node fed frames, the simulator's NMT master, the Sync-silence and
pause rule, the parent-death helper and the udp_multicast refusal (no bus of it is opened)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time

import can
import numpy as np
import pytest

from bms_node.node import BmsNode, NodeConfig
from bms_node.sync_watch import JUMP, SILENCE, SyncWatch, on_watch
from bus_sim.cli import main
from bus_sim.core.engine import TickEngine
from bus_sim.core.liveness import LostNode, SilenceMonitor
from bus_sim.logs.runlog import RunLog
from bus_sim.runners.echoing import refuse_echoing
from dbc.codec import get_codec
from dbc.nmt import Nmt, NmtCommand, NmtState, nmt_frame, parse_command
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario

CODEC = get_codec()
SCENARIO = load_scenario(shipped("case1"))


def _node(nid: int = 2) -> BmsNode:
    return BmsNode(NodeConfig.from_scenario(SCENARIO, nid))


def _tick(node: BmsNode, k: int) -> list[can.Message]:
    """Meas(k) then Sync(k) into the node; what it answers to both."""
    meas = CODEC.encode("Meas", node.node_id, {"SoC": 0.6, "Load": 0.05}, counter=k)
    out = node.on_frame(meas)
    return out + node.on_frame(CODEC.encode("Sync", None, {"Tick": k, "PeriodMs": 10000}))


def _kinds(frames: list[can.Message]) -> list[tuple[str, int | None]]:
    out = []
    for m in frames:
        d = CODEC.decode(m)
        out.append((d.kind, d.signals.get("NodeState")))
    return out


def test_nmt_commands_parse_only_for_this_node_or_all():
    assert parse_command(bytes([0x01, 2]), 2) is NmtCommand.START
    assert parse_command(bytes([0x02, 0]), 2) is NmtCommand.STOP
    assert parse_command(bytes([0x02, 3]), 2) is None  # another node's
    assert parse_command(bytes([0x02]), 2) is None  # wrong length
    assert parse_command(bytes([0x03, 2]), 2) is None  # no such command
    frame = nmt_frame(NmtCommand.RESET_COMMUNICATION, 7)
    assert (frame.arbitration_id, bytes(frame.data), frame.is_extended_id) == (
        0,
        b"\x82\x07",
        False,
    )


def test_state_machine_transitions():
    nmt = Nmt(auto_start=False)
    assert nmt.state is NmtState.PRE_OPERATIONAL  # after boot-up, waiting for "start"
    assert not nmt.command(NmtCommand.START) and nmt.state is NmtState.OPERATIONAL
    assert not nmt.command(NmtCommand.STOP) and nmt.state is NmtState.STOPPED
    assert not nmt.command(NmtCommand.ENTER_PRE_OPERATIONAL)
    assert nmt.state is NmtState.PRE_OPERATIONAL
    assert nmt.command(NmtCommand.RESET_NODE) and nmt.command(NmtCommand.RESET_COMMUNICATION)
    assert nmt.commands == {
        "start": 1,
        "stop": 1,
        "enter_pre_operational": 1,
        "reset_node": 1,
        "reset_communication": 1,
    }
    assert nmt.stop_self() and not nmt.stop_self() and nmt.self_stops == 1
    assert Nmt().state is NmtState.OPERATIONAL  # self-starting


def test_a_stopped_node_sends_its_heartbeat_only_and_a_reset_brings_it_back():
    node = _node(2)
    node.announce = True
    assert [k for k, _ in _kinds(_tick(node, 0))] == ["Est", "Diag", "Heartbeat", "Cmd"]
    assert [k for k, _ in _kinds(_tick(node, 1))] == ["Est", "Cmd"]
    # stop: the node confirms with its heartbeat (state 4) at once, then answers nothing ...
    assert _kinds(node.on_frame(nmt_frame(NmtCommand.STOP, 2))) == [("Heartbeat", 4)]
    z = node.z_power
    for k in range(2, 10):
        assert _tick(node, k) == []
    # ... but a Sync of a heartbeat tick, with its heartbeat only; it does not integrate
    assert _kinds(_tick(node, 10)) == [("Heartbeat", 4)]
    assert node.z_power == z and node.last_tick == 1
    # another node's command is not ours; start all is
    assert node.on_frame(nmt_frame(NmtCommand.START, 3)) == [] and not node.nmt.operational
    # reset node: boot state, boot-up announced; self-starting: the next tick answers again
    node.z_power = 0.25
    assert _kinds(node.on_frame(nmt_frame(NmtCommand.RESET_NODE, 0))) == [("Heartbeat", 0)]
    assert node.z_power == 0.0 and node.soc is None and node.nmt.operational
    assert [k for k, _ in _kinds(_tick(node, 11))] == ["Est", "Cmd"]


def test_pre_operational_waits_for_start_and_reset_communication_resets():
    node = _node(3)
    node.nmt.hold_for_start()
    assert _kinds(_tick(node, 0)) == [("Heartbeat", 0x7F)]  # a heartbeat tick
    assert _tick(node, 1) == [] and node.soc is None  # Meas not taken in
    node.on_frame(nmt_frame(NmtCommand.START, 3))
    assert [k for k, _ in _kinds(_tick(node, 2))] == ["Est", "Cmd"]
    out = node.on_frame(nmt_frame(NmtCommand.ENTER_PRE_OPERATIONAL, 3))
    assert _kinds(out) == [("Heartbeat", 0x7F)] and _tick(node, 3) == []
    node.on_frame(nmt_frame(NmtCommand.RESET_COMMUNICATION, 3))
    assert node.nmt.operational and node.last_tick is None  # not announced: in-process node


def test_a_node_that_stopped_by_itself_forgets_the_sync_sequence():
    node = _node(2)
    _tick(node, 5)
    assert _kinds(node.stop_self()) == [("Heartbeat", 4)] and node.stop_self() == []
    # 100 ticks later (more than the 16 a Sync may jump): accepted, not a bad Sync
    assert _kinds(_tick(node, 110)) == [("Heartbeat", 4)]
    assert node.drops["bad_sync"] == 0


def test_neighbour_boot_ups_are_counted_and_change_nothing():
    node = _node(2)  # neighbours 1 and 3 on case1's ring
    _tick(node, 0)
    z = (node.z_power, node.z_soc)
    for nid, state in ((1, 0), (3, 5), (4, 0)):  # 4 is no neighbour of 2
        node.on_frame(CODEC.encode("Heartbeat", nid, {"NodeState": state}))
    assert node.neighbour_boot_ups == 1 and (node.z_power, node.z_soc) == z


def test_step_of_a_stopped_node_on_its_own_timer():
    node = _node(2)
    node.on_frame(CODEC.encode("Meas", 2, {"SoC": 0.6, "Load": 0.05}, counter=0))
    assert node.step(0, 10000.0)
    assert _kinds(node.on_frame(nmt_frame(NmtCommand.STOP, 2))) == [("Heartbeat", 4)]
    assert node.step(1, 10000.0) == [] and node.step(2, 10000.0) == []
    assert _kinds(node.step(10, 10000.0)) == [("Heartbeat", 4)] and node.step(10, 10000.0) == []


def test_sync_watch_fires_on_silence_and_on_a_jump():
    watch = SyncWatch(1.0)
    assert watch.check(0.0) is None
    watch.synced(0.0)
    for t in np.arange(0.1, 1.0, 0.1):
        assert watch.check(float(t)) is None
    assert watch.check(1.05) == SILENCE and watch.check(1.1) is None  # once per silence
    watch.synced(1.1)
    assert watch.check(3.0) == JUMP and watch.jumps == 1  # 1.9 s without a pass
    assert SyncWatch(None).check(1e9) is None
    with pytest.raises(ValueError, match="positive"):
        SyncWatch(0.0)


def test_on_a_jump_the_queue_is_discarded_and_the_node_stops():
    node = _node(2)
    tx = can.Bus(interface="virtual", channel="nmt-jump")
    rx = can.Bus(interface="virtual", channel="nmt-jump")
    try:
        for k in range(5):  # stale Syncs queued while the process slept
            tx.send(CODEC.encode("Sync", None, {"Tick": k, "PeriodMs": 10000}))
        watch = SyncWatch(1.0)
        out = on_watch(JUMP, watch, node, rx)
        assert watch.discarded == 5 and rx.recv(0.0) is None
        assert _kinds(out) == [("Heartbeat", 4)] and node.nmt.state is NmtState.STOPPED
    finally:
        tx.shutdown()
        rx.shutdown()


class _Bus(can.BusABC):
    """Records what the engine sends; hands it the frames of :attr:`inbox`."""

    def __init__(self) -> None:
        self.sent: list[can.Message] = []
        self.inbox: list[can.Message] = []
        super().__init__(channel="nmt-test")

    def send(self, msg, timeout=None):
        self.sent.append(msg)

    def _recv_internal(self, timeout):
        return (self.inbox.pop(0), False) if self.inbox else (None, False)


def test_nmt_master_stops_a_lost_node_resets_it_when_heard_and_restarts_it(tmp_path):
    bus = _Bus()
    log = RunLog(str(tmp_path / "m.mcap"), SCENARIO, {"mode": "test"})
    engine = TickEngine(SCENARIO, bus, log=log)
    monitor = SilenceMonitor(engine.ids, 3)
    engine.nmt.monitor = monitor
    engine.nmt.stop_lost = True
    try:
        engine.begin(40, 40 * engine.dt_h)
        monitor.lost(40, [3])  # declared
        engine.dead_from[3] = 41
        engine.heartbeat_loss(LostNode(3, 40, 40 * engine.dt_h, 37), 3)
        assert [bytes(m.data) for m in bus.sent] == [b"\x02\x03"]  # NMT stop node 3
        engine.begin(50, 50 * engine.dt_h)
        bus.inbox = [CODEC.encode("Heartbeat", 3, {"NodeState": 4})] * 2
        assert engine.recv(0.0) is None and engine.recv(0.0) is None  # for the NMT master
        assert [bytes(m.data) for m in bus.sent[1:]] == [b"\x81\x03"]  # one reset, not two
        bus.inbox = [CODEC.encode("Heartbeat", 3, {"NodeState": 0})]
        assert engine.recv(0.0) is None
        assert bytes(bus.sent[-1].data) == b"\x01\x03"  # start
        assert engine.dead_from[3] == float("inf") and 3 not in monitor.declared
        # a boot-up of a node never stopped (a late announcement) starts nothing
        bus.inbox = [CODEC.encode("Heartbeat", 2, {"NodeState": 0})]
        assert engine.recv(0.0) is None and len(bus.sent) == 3
        assert engine.nmt.sent == {"stop": 1, "reset_node": 1, "start": 1}
        assert engine.nmt.boot_ups == [(3, 50)]
    finally:
        engine.finish()
        log.close()
        bus.shutdown()
    from bus_sim.mcaplog import iter_json

    events = [
        (r["kind"], r["node"]) for _, _, r in iter_json(str(tmp_path / "m.mcap"), "/sim/events")
    ]
    assert events == [
        ("heartbeat_loss", 3),
        ("nmt", 3),
        ("node_loss", 3),  # tick 50: not alive since tick 41
        ("nmt", 3),
        ("boot_up", 3),
        ("nmt", 3),
        ("node_rejoin", 3),
    ]


def test_udp_multicast_is_refused_in_one_line_before_a_bus_is_opened(tmp_path, capsys):
    with pytest.raises(Exception, match="own frames back"):
        refuse_echoing("udp_multicast", "--processes")
    refuse_echoing("remote", "--processes")  # others pass
    case1 = str(shipped("case1"))
    for extra in ([], ["--processes"], ["--realtime"]):
        out = tmp_path / "u.mcap"
        assert main(["run", case1, "-i", "udp_multicast", "-o", str(out), "-q", *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "udp_multicast" in err[0] and "logged twice" in err[0], err
        assert not out.exists()
    assert main(["sim", case1, "-i", "udp_multicast", "-o", str(tmp_path / "s.mcap")]) == 2
    assert "own frames back" in capsys.readouterr().err


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf"])
def test_bad_sync_timeout_is_one_line(tmp_path, capsys, value):
    case1 = str(shipped("case1"))
    code = main(
        ["run", case1, "--processes", "--sync-timeout", value, "-o", str(tmp_path / "x.mcap")]
    )
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("bess-hil: error: --sync-timeout") and "\n" not in err
    assert main(["node", case1, "--node-id", "1", "--sync-timeout", value]) == 2


@pytest.mark.wallclock
def test_die_with_parent_kills_the_child_of_a_sigkilled_parent(tmp_path):
    """A parent starts a child with :func:`pdeathsig_preexec`; SIGKILL of the parent ends it."""
    pidfile = tmp_path / "child.pid"
    parent_code = textwrap.dedent(
        f"""
        import subprocess, sys, time
        from bus_sim.runners.lifetime import pdeathsig_preexec
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"],
                                 preexec_fn=pdeathsig_preexec())
        open({str(pidfile)!r}, "w").write(str(child.pid))
        time.sleep(60)
        """
    )
    parent = subprocess.Popen([sys.executable, "-c", parent_code])
    try:
        deadline = time.monotonic() + 20
        while not (pidfile.exists() and pidfile.read_text()) and time.monotonic() < deadline:
            time.sleep(0.05)
        child = int(pidfile.read_text())
        assert _alive(child)
        parent.kill()
        parent.wait()
        deadline = time.monotonic() + 3
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(child)
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()


def _alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie, dead but not yet reaped by init, is not running)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_parent_watch_sees_the_parent_change(monkeypatch):
    from bus_sim.runners.lifetime import ParentWatch

    watch = ParentWatch()
    assert not watch.parent_gone()
    monkeypatch.setattr(os, "getppid", lambda: 1)
    assert watch.parent_gone()


def test_a_killed_runs_temporary_directory_goes_with_the_next_run(tmp_path):
    from bus_sim.runners.lifetime import remove_stale_tmpdirs

    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()  # a process that no longer runs (a run killed by SIGKILL)
    stale = tmp_path / f"bess-hil-nodes-{gone.pid}-abc"
    ours = tmp_path / f"bess-hil-nodes-{os.getpid()}-def"
    other = tmp_path / "bess-hil-nodes-notapid"
    for d in (stale, ours, other):
        d.mkdir()
        (d / "node1.err").write_text("x")
    assert remove_stale_tmpdirs("bess-hil-nodes-", root=str(tmp_path)) == [str(stale)]
    assert not stale.exists() and ours.exists() and other.exists()
