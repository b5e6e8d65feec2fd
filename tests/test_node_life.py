"""A node life that recovers (CiA 301 nodes, the simulator as CiA 302-2 NMT master) and the end
of a run (issue 25).

* Start-up: a node that sends its boot-up once and stays silent until started, and one that
  sends pre-operational heartbeats (``bess-hil node``), are both started, whether they boot
  before ``bess-hil sim`` (its reset communication makes them boot again) or after it.
* Under ``sim`` (lockstep, ``--timeout 1``): a ``bess-hil node`` stalled 4 s (SIGSTOP) gets
  ``heartbeat_loss``, NMT stop, reset and rejoin; its answers to the Syncs that queued while it
  was stalled are dropped and counted, never logged.
* Three forged NMT "stop all" frames early in a ``run --processes`` (lockstep, and real time)
  leave every node sending Cmd again long before the run's last quarter.
* The end of the run (``RunEnd``): node processes exit 0 within 2 s of it, after ``sim`` and
  after ``run --processes``, without a signal; ``--stay`` keeps a node for the next run.
* Unit checks of the pieces: the node's NMT hold and its RunEnd, the master's reset rule, the
  engine's stale-answer rule, RunEnd through the SecOC endpoint and a node's fault layer, the
  example DUT's start-up.

The process tests are wall-clock bound (node processes on a ZeroMQ proxy): marked wallclock, each
bounded well under 30 s.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
from childproc import wait_for_partial_log
from scenario_files import shortened

from bms_node.agent import NodeAgent
from bms_node.node import BmsNode, NodeConfig
from bus_sim.core.bootup import RUN_COMPLETED, run_end_frame
from bus_sim.core.engine import TickEngine
from bus_sim.core.faultbus import NodeFaultLayer
from bus_sim.logs.log_trace import load_run
from bus_sim.logs.runlog import RunLog
from bus_sim.mcaplog import iter_json
from dbc.codec import get_codec
from dbc.layout import RUN_END_ID
from dbc.nmt import NmtCommand, NmtState, nmt_frame
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario, loads_scenario

BESS_HIL = [sys.executable, "-m", "bus_sim"]
CODEC = get_codec()
SCENARIO = load_scenario(shipped("case1"))
PERIOD_S = SCENARIO.timing.period_s
#: Node processes must be gone this long after the end of the run (the issue's bound), s.
EXIT_BOUND_S = 2.0
ENV = dict(os.environ, PYTHONUNBUFFERED="1")


# ------------------------------------------------------------------------------ helpers
@pytest.fixture
def channel() -> Iterator[str]:
    """A ZeroMQ proxy of this test's own (a thread of this process) on a short ipc path."""
    from bus_sim.zmqbus import Broker

    directory = tempfile.mkdtemp(prefix="life-", dir="/tmp")
    try:
        with Broker(f"ipc://{directory}/bus") as broker:
            yield broker.channel
    finally:
        shutil.rmtree(directory, ignore_errors=True)


def _bus(channel: str, ids=None):
    from bus_sim.zmqbus import ZmqBus

    filters = None
    if ids is not None:
        filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]
    return ZmqBus(channel, can_filters=filters)


def _node(path: Path, nid: int, channel: str, err: Path, *extra: str) -> subprocess.Popen:
    with open(err, "w") as fh:
        return subprocess.Popen(
            [*BESS_HIL, "node", "--node-id", str(nid), str(path), "-i", "zmq", "-c", channel,
             *extra],
            stdout=subprocess.DEVNULL, stderr=fh, env=ENV,
        )  # fmt: skip


def _sim(path: Path, channel: str, log: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [*BESS_HIL, "sim", str(path), "-i", "zmq", "-c", channel, "-q", "-o", str(log),
         "--startup-timeout", "20", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
    )  # fmt: skip


def _reap(*procs: subprocess.Popen) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)


class RunEndWatch:
    """Listens on the bus for the simulator's RunEnd and records when it arrived."""

    def __init__(self, channel: str) -> None:
        self.bus = _bus(channel, [RUN_END_ID])
        self.at: float | None = None
        self.frame: can.Message | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set() and self.at is None:
            msg = self.bus.recv(0.05)
            if msg is not None and msg.arbitration_id == RUN_END_ID:
                self.at, self.frame = time.monotonic(), msg

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()


def _exit_latency(procs: dict[int, subprocess.Popen], since: float, limit: float) -> dict:
    """When each process exited (s after ``since``), polled up to ``limit`` s after it."""
    gone: dict[int, float] = {}
    while len(gone) < len(procs) and time.monotonic() < since + limit:
        for nid, proc in procs.items():
            if nid not in gone and proc.poll() is not None:
                gone[nid] = time.monotonic() - since
        time.sleep(0.01)
    return gone


class SilentNode:
    """A CiA 301 node with no producer heartbeat: one boot-up at its start (and one after every
    reset), then silent until the NMT master starts it. The stock node code on a bus of this
    process (:class:`NodeAgent`), announcing nothing else."""

    def __init__(self, scenario, nid: int, channel: str) -> None:
        self.node = BmsNode(NodeConfig.from_scenario(scenario, nid))
        self.node.nmt.hold_for_start()
        self.node.announce = True  # its boot-up after a reset (the master's reset communication)
        self.bus = _bus(channel, sorted(self.node.listen_ids | {0}))
        self.agent = NodeAgent(self.node, self.bus)

    def start(self) -> None:
        self.agent.start()
        self.bus.send(self.node.boot_frame())

    def close(self) -> None:
        self.agent.stop()
        self.bus.shutdown()


def _wait_for_reset(bus, timeout_s: float = 20.0) -> None:
    """Until the simulator's reset communication to every node is seen on ``bus``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = bus.recv(0.1)
        if msg is not None and bytes(msg.data) == b"\x82\x00":
            return
    raise AssertionError("the simulator sent no reset communication")


def _cmd_ticks(log: Path, nid: int) -> list[int]:
    fid = CODEC.frame_id("Cmd", nid)
    frames = load_run(str(log), keep_frames=True).frames
    return [int(f.timestamp // PERIOD_S) for f in frames if f.arbitration_id == fid]


def _events(log: Path, nid: int | None = None) -> list[dict]:
    return [r for _, _, r in iter_json(str(log), "/sim/events") if nid is None or r["node"] == nid]


# ----------------------------------------------------------------- start-up, both orders
@pytest.mark.wallclock
@pytest.mark.parametrize("first", ["nodes", "simulator"])
def test_silent_and_heartbeating_nodes_are_started_whoever_starts_first(tmp_path, channel, first):
    """Nodes 1 and 2 boot once and stay silent until started; nodes 3 and 4 are ``bess-hil
    node`` (one boot-up, then pre-operational heartbeats). Node-first, their first boot-ups
    are lost (nobody listens yet): the simulator's reset communication makes them boot again.
    Every node answers every tick from tick 0; the node processes exit on RunEnd."""
    path = shortened("case1", tmp_path, 0.05, "startup")
    scenario = load_scenario(path)
    n_ticks = scenario.timing.n_ticks + 1
    log = tmp_path / "startup.mcap"
    silent: list[SilentNode] = []
    procs: dict[int, subprocess.Popen] = {}
    sim = None
    watch = RunEndWatch(channel)
    try:

        def start_nodes() -> None:  # (their buses open here: they hear nothing before)
            silent.extend(SilentNode(scenario, nid, channel) for nid in (1, 2))
            for node in silent:
                node.start()
            for nid in (3, 4):
                procs[nid] = _node(path, nid, channel, tmp_path / f"n{nid}.err")

        if first == "nodes":
            start_nodes()
            time.sleep(3.0)  # booted and announced: the stock ones heartbeat meanwhile
            sim = _sim(path, channel, log, "--timeout", "10")
        else:
            with _bus(channel, [0]) as nmt:
                sim = _sim(path, channel, log, "--timeout", "10")
                _wait_for_reset(nmt)  # the simulator listens
            start_nodes()
        out, err = sim.communicate(timeout=60)
        assert sim.returncode == 0, out + err
        assert watch.at is not None, "no RunEnd on the bus"
        gone = _exit_latency(procs, watch.at, 5.0)
        codes = {nid: p.returncode for nid, p in procs.items()}
        print(f"{first} first: node processes gone {gone} s after RunEnd; codes {codes}")
        assert codes == {3: 0, 4: 0}
        assert all(t <= EXIT_BOUND_S for t in gone.values()), gone
        # every node started before tick 0: 4 Cmd frames per tick, none missing
        for nid in (1, 2, 3, 4):
            assert _cmd_ticks(log, nid) == list(range(n_ticks)), nid
        for node in silent:
            assert node.node.run_end == (n_ticks - 1, RUN_COMPLETED)
            resets = node.node.nmt.commands.get("reset_communication", 0)
            # node first: the master's reset came after its boot-up, it booted again
            assert resets == (1 if first == "nodes" else 0), node.node.nmt.commands
            assert node.node.nmt.commands.get("start") == 1
        assert "RunEnd frames" in (tmp_path / "n3.err").read_text()
    finally:
        watch.close()
        for node in silent:
            node.close()
        _reap(*procs.values(), *([sim] if sim is not None else []))


# ----------------------------------------------------------------- a stalled node under sim
@pytest.mark.wallclock
def test_a_stalled_node_under_sim_is_stopped_reset_and_rejoins_its_stale_answers_dropped(
    tmp_path, channel
):
    """``bess-hil sim --timeout 1``, four ``bess-hil node`` (default --sync-timeout 10 s: a
    4 s stall is no pause to them, node 3 answers the Syncs that queued): heartbeat_loss, NMT
    stop, reset, boot-up, start, rejoin; the stale answers are dropped and counted."""
    path = shortened("case1", tmp_path, 3.0, "stall")  # 1081 ticks, ~10 s wall
    log = tmp_path / "stall.mcap"
    summary = tmp_path / "stall.json"
    procs = {nid: _node(path, nid, channel, tmp_path / f"n{nid}.err") for nid in (1, 2, 3, 4)}
    watch = RunEndWatch(channel)
    sim = _sim(path, channel, log, "--timeout", "1", "--summary-json", str(summary))
    try:
        wait_for_partial_log(log, timeout_s=25)
        time.sleep(0.5)
        os.kill(procs[3].pid, signal.SIGSTOP)
        stopped = time.monotonic()
        time.sleep(4.0)
        os.kill(procs[3].pid, signal.SIGCONT)
        stall_s = time.monotonic() - stopped
        out, err = sim.communicate(timeout=60)
        assert sim.returncode == 0, out + err
        assert watch.at is not None
        gone = _exit_latency(procs, watch.at, 5.0)
        assert {nid: p.returncode for nid, p in procs.items()} == dict.fromkeys((1, 2, 3, 4), 0)
        assert all(t <= EXIT_BOUND_S for t in gone.values()), gone
    finally:
        watch.close()
        if procs[3].poll() is None:
            os.kill(procs[3].pid, signal.SIGCONT)
        _reap(*procs.values(), sim)
    events = _events(log, 3)
    life = [
        (r["kind"], r.get("detail", {}).get("command"))
        for r in events
        if r["kind"] not in ("watchdog", "plant_clamp", "stale_answer")
    ]
    # the master repeats its reset (every 10 ticks) until the node boots: a node that works
    # through its queued frames first, on a loaded machine, may be reset twice before it boots
    resets = [i for i, e in enumerate(life) if e == ("nmt", "reset_node")]
    assert resets and resets == list(range(resets[0], resets[0] + len(resets))), life
    once = life[: resets[0] + 1] + life[resets[-1] + 1 :]
    assert once == [
        ("heartbeat_loss", None),
        ("nmt", "stop"),
        ("node_loss", None),
        ("nmt", "reset_node"),
        ("boot_up", None),
        ("nmt", "start"),
        ("node_rejoin", None),
    ], life
    stale = [r for r in events if r["kind"] == "stale_answer"]
    dropped = json.loads(summary.read_text())["sim_drops"]["3"]["stale_answer"]
    assert stale and len(stale) == dropped, (stale, dropped)
    assert {r["detail"]["frame"] for r in stale} <= {"Est", "Cmd", "Diag", "Heartbeat"}
    assert f"answers to stale Syncs dropped: {dropped} (node 3 {dropped};" in out, out
    assert "node 3 lost at tick" in err, err
    # never logged into the current tick: every Est and Cmd of node 3 in the log carries the
    # alive counter of the tick it is logged in
    frames = load_run(str(log), keep_frames=True).frames
    own = {CODEC.frame_id(k, 3) for k in ("Est", "Cmd")}
    for f in frames:
        if f.arbitration_id in own:
            assert f.data[1] & 0xF == int(f.timestamp // PERIOD_S) % 16, f
    # rejoined: Cmd of node 3 again up to the last tick
    boot = next(r for r in events if r["kind"] == "boot_up")
    ticks = _cmd_ticks(log, 3)
    n_ticks = load_scenario(path).timing.n_ticks
    assert ticks[-1] == n_ticks and any(t > boot["t_h"] * 3600 / PERIOD_S for t in ticks)
    loss = next(r for r in events if r["kind"] == "heartbeat_loss")
    print(
        f"stalled {stall_s:.2f} s: lost at tick {round(loss['t_h'] * 3600 / PERIOD_S)}, "
        f"rejoined at tick {round(boot['t_h'] * 3600 / PERIOD_S)}; {dropped} stale answers "
        f"dropped ({sorted((r['detail']['frame'], r['detail']['counter']) for r in stale)}); "
        f"node processes gone {max(gone.values()):.3f} s after RunEnd"
    )


# ----------------------------------------------------------------- forged stop-all frames
FORGED_AT = (5, 8, 12)  # three NMT "stop all" frames, early in the run


def _forged_run(tmp_path, channel, realtime=None, hours=2.0, forged_at=FORGED_AT):
    """``run --processes`` of Case 1 on ``channel`` (its broker ours), with NMT [0x02, 0] sent
    from a bus of its own at the start of ``forged_at`` ticks; the run's node processes' exit
    after the run is timed (and every signal sent to them recorded)."""
    from bus_sim.runners import processes, run_processes

    path = shortened("case1", tmp_path, hours, "forged")
    scenario = load_scenario(path)
    forger: dict = {}

    def forge(tick, nodes):
        if "bus" not in forger:
            forger["bus"] = _bus(channel, [])
        if tick in forged_at:
            forger["bus"].send(nmt_frame(NmtCommand.STOP, 0))

    from bus_sim.core.nmt_master import NmtMaster

    timing: dict = {}
    signals: list = []
    stop_nodes = processes.stop_nodes
    end_run = NmtMaster.end_run

    def timed_end(self, tick, reason):
        sent = end_run(self, tick, reason)
        timing.setdefault("run_end", time.monotonic())
        return sent

    def timed_stop(nodes, *a, **k):
        # every node process gone, s after the RunEnd (polled from here on: the time until
        # here is an upper bound when they are gone already)
        t_end = timing.get("run_end", time.monotonic())
        while any(n.proc.poll() is None for n in nodes) and time.monotonic() < t_end + 5.0:
            time.sleep(0.005)
        timing["gone"] = time.monotonic() - t_end
        return stop_nodes(nodes, *a, **k)

    send_signal = subprocess.Popen.send_signal

    def recorded(self, sig):
        signals.append(sig)
        return send_signal(self, sig)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(processes, "stop_nodes", timed_stop)
        mp.setattr(NmtMaster, "end_run", timed_end)
        mp.setattr(subprocess.Popen, "send_signal", recorded)
        log = tmp_path / "forged.mcap"
        try:
            run = run_processes(
                scenario, str(log), interface="zmq", channel=channel, start_broker=False,
                reply_timeout_s=1.0, on_tick=forge, realtime=realtime,
            )  # fmt: skip
        finally:
            if "bus" in forger:
                forger["bus"].shutdown()
    return scenario, log, run, timing, signals


def _back_at(log: Path, scenario, after: int) -> int:
    """The first tick at or after ``after`` from which every node sent Cmd in every tick."""
    every = [set(_cmd_ticks(log, nid)) for nid in scenario.node_ids]
    n = scenario.timing.n_ticks
    return next((k for k in range(after, n + 1) if all(k in s for s in every)), -1)


@pytest.mark.wallclock
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_three_forged_stop_all_frames_leave_every_node_sending_cmd_again(tmp_path, channel, mode):
    """Forged "stop all" at ticks 5, 8 and 12 of a 4-node ``run --processes``: each node is
    reset and started again every time; every node sends Cmd again by tick 12 + 22 (the
    master's documented bound, bus_sim/core/nmt_master.py), far before the last quarter. The
    node processes exit by themselves on RunEnd: no signal."""
    from bus_sim.core.realtime import RealtimeOptions

    if mode == "lockstep":  # 0.5 h: 181 ticks, the bound (tick 34) in the first fifth
        scenario, log, run, timing, signals = _forged_run(tmp_path, channel, hours=0.5)
    else:  # 0.5 h = 180 ticks at 50 ms: 9 s
        rt = RealtimeOptions.make(load_scenario(shipped("case1")), cycle_ms=50)
        scenario, log, run, timing, signals = _forged_run(
            tmp_path, channel, realtime=rt, hours=0.5, forged_at=(20, 24, 40)
        )
    n = scenario.timing.n_ticks
    forged = FORGED_AT if mode == "lockstep" else (20, 24, 40)
    assert run.result.ticks == n + 1 and not run.result.interrupted
    back = [_back_at(log, scenario, k + 1) for k in forged]
    resets = [r for r in _events(log) if r.get("detail", {}).get("command") == "reset_node"]
    print(
        f"{mode}: forged stop-all at ticks {forged}; every node sends Cmd again from ticks "
        f"{back}; {len(resets)} resets; node processes gone {timing['gone']:.3f} s after RunEnd"
    )
    assert -1 not in back and back[-1] <= forged[-1] + 22 < 0.75 * n, back
    assert {r["node"] for r in resets} == set(scenario.node_ids)
    for nid in scenario.node_ids:  # to the end
        assert _cmd_ticks(log, nid)[-1] == n, nid
    assert timing["gone"] <= EXIT_BOUND_S and signals == [], (timing, signals)
    assert {node.node_id: node.proc.returncode for node in run.nodes} == dict.fromkeys(
        scenario.node_ids, 0
    )


# ----------------------------------------------------------------- the end of the run
@pytest.mark.wallclock
@pytest.mark.parametrize("secured", [False, True], ids=["plain", "secoc"])
def test_stay_keeps_a_node_for_the_next_run(tmp_path, channel, secured):
    """Two ``sim`` runs; node 3 is ``bess-hil node --stay``: after the first RunEnd the others
    exit within 2 s, node 3 waits (boot-up, pre-operational heartbeats) and is started by the
    second run, which it answers from tick 0 (with SecOC: its endpoint starts afresh after the
    authenticated RunEnd, so the second run's NMT, Sync and Meas of tick 0 are not stale)."""
    path = shortened("case1", tmp_path, 0.05, "stay")
    if secured:
        path.write_text(path.read_text() + '\n[security]\nprofile = "classic"\n')
    n_ticks = load_scenario(path).timing.n_ticks + 1
    stay = _node(path, 3, channel, tmp_path / "n3.err", "--stay")
    others: list[subprocess.Popen] = []
    beats = _bus(channel, [CODEC.frame_id("Heartbeat", 3)])
    try:
        for run in (1, 2):
            procs = {nid: _node(path, nid, channel, tmp_path / f"r{run}n{nid}.err")
                     for nid in (1, 2, 4)}  # fmt: skip
            others += procs.values()
            watch = RunEndWatch(channel)
            log = tmp_path / f"stay{run}.mcap"
            sim = _sim(path, channel, log, "--timeout", "10")
            try:
                out, err = sim.communicate(timeout=60)
            finally:
                watch.close()
            assert sim.returncode == 0, out + err
            assert watch.at is not None
            gone = _exit_latency(procs, watch.at, 5.0)
            assert sorted(gone) == [1, 2, 4] and max(gone.values()) <= EXIT_BOUND_S, gone
            assert _cmd_ticks(log, 3) == list(range(n_ticks))
            # node 3 waits: one boot-up, then its pre-operational heartbeat every 0.5 s (what
            # it sent after the RunEnd, by the frames' times: the senders' clocks, one host)
            assert watch.frame is not None
            seen = []
            deadline = time.monotonic() + 2.5
            while time.monotonic() < deadline:
                msg = beats.recv(0.1)
                if msg is not None and msg.timestamp > watch.frame.timestamp:
                    seen.append((bytes(msg.data), msg.timestamp))
            assert stay.poll() is None, "the --stay node exited"
            states = [data for data, _ in seen]
            assert states[0] == b"\x00" and set(states[1:]) == {b"\x7f"}, states
            gaps = [b[1] - a[1] for a, b in zip(seen[1:], seen[2:])]
            assert gaps and all(0.4 < g < 0.7 for g in gaps), gaps
    finally:
        beats.shutdown()
        if stay.poll() is None:
            stay.send_signal(signal.SIGTERM)
        try:
            stay.wait(20)  # a node bounds its own shutdown (node_cmd.SHUTDOWN_BOUND_S)
        finally:
            if stay.poll() is None:
                stay.kill()
            _reap(*others)
    err = (tmp_path / "n3.err").read_text()
    assert stay.returncode == 0, err[-4000:]
    assert "(Completed; 2 RunEnd frames)" in err


@pytest.mark.wallclock
def test_sim_realtime_runs_real_time_nodes_and_they_exit_on_run_end(tmp_path, channel):
    path = shortened("case1", tmp_path, 0.1, "rt")  # 37 ticks at 50 ms
    log = tmp_path / "rt.mcap"
    rt = ["--realtime", "--cycle-ms", "50"]
    procs = {nid: _node(path, nid, channel, tmp_path / f"n{nid}.err", *rt) for nid in (1, 2, 3, 4)}
    watch = RunEndWatch(channel)
    sim = _sim(path, channel, log, *rt)
    try:
        out, err = sim.communicate(timeout=60)
        assert sim.returncode == 0, out + err
        assert "real time: x200" in out, out
        gone = _exit_latency(procs, watch.at or time.monotonic(), 5.0)
        assert {nid: p.returncode for nid, p in procs.items()} == dict.fromkeys((1, 2, 3, 4), 0)
        assert max(gone.values()) <= EXIT_BOUND_S, gone
    finally:
        watch.close()
        _reap(*procs.values(), sim)
    assert load_run(str(log)).run_info.get("mode") == "realtime, processes"


# ----------------------------------------------------------------- the pieces, unit checks
def _tick(node: BmsNode, k: int) -> list[can.Message]:
    meas = CODEC.encode("Meas", node.node_id, {"SoC": 0.6, "Load": 0.05}, counter=k)
    out = node.on_frame(meas)
    return out + node.on_frame(CODEC.encode("Sync", None, {"Tick": k, "PeriodMs": 10000}))


def _states(frames: list[can.Message]) -> list[int]:
    return [m.data[0] for m in frames if m.arbitration_id == 0x700 + 2]


def test_a_held_node_boots_pre_operational_until_its_first_start_then_self_starts():
    node = BmsNode(NodeConfig.from_scenario(SCENARIO, 2))
    node.nmt.hold_for_start()
    node.announce = True
    assert _states(node.on_frame(nmt_frame(NmtCommand.RESET_COMMUNICATION, 0))) == [0]
    assert node.nmt.state is NmtState.PRE_OPERATIONAL and node.nmt.held
    assert node.stop_self() == [] and node.nmt.state is NmtState.PRE_OPERATIONAL  # no run yet
    node.on_frame(nmt_frame(NmtCommand.START, 0))
    assert not node.nmt.held and [m.arbitration_id for m in _tick(node, 0)][-1] == 0x282
    assert _states(node.on_frame(nmt_frame(NmtCommand.RESET_NODE, 2))) == [0]
    assert node.nmt.operational  # started once: self-starting after a reset


def test_run_end_is_recorded_and_a_staying_node_is_held_for_the_next_run():
    node = BmsNode(NodeConfig.from_scenario(SCENARIO, 2))
    node.nmt.hold_for_start()
    node.announce = True
    assert node.wants(RUN_END_ID) and RUN_END_ID in node.listen_ids
    assert RUN_END_ID not in node.frame_ids  # (in-process routing unchanged)
    node.on_frame(nmt_frame(NmtCommand.START, 0))
    _tick(node, 0)
    assert node.on_frame(run_end_frame(41, RUN_COMPLETED)) == []
    assert node.run_end == (41, 0) and node.run_ends == 1 and node.nmt.operational
    assert node.last_tick == 0  # its state kept for its report
    node.on_frame(can.Message(arbitration_id=RUN_END_ID, data=b"\x01", is_extended_id=False))
    assert node.run_ends == 1  # not the frame (DLC 8)
    node.stay = True
    assert _states(node.on_frame(run_end_frame(41, RUN_COMPLETED))) == [0]  # boot-up
    assert node.nmt.held and node.nmt.state is NmtState.PRE_OPERATIONAL
    assert node.last_tick is None and node.soc is None and node.run_ends == 2


class _Bus(can.BusABC):
    def __init__(self) -> None:
        self.sent: list[can.Message] = []
        self.inbox: list[can.Message] = []
        super().__init__(channel="life-test")

    def send(self, msg, timeout=None):
        self.sent.append(msg)

    def _recv_internal(self, timeout):
        return (self.inbox.pop(0), False) if self.inbox else (None, False)


@contextlib.contextmanager
def _engine(tmp_path, processes: bool = True):
    bus = _Bus()
    log = RunLog(str(tmp_path / "e.mcap"), SCENARIO, {"mode": "test"})
    engine = TickEngine(SCENARIO, bus, log=log)
    engine.nmt.stop_lost = processes
    try:
        yield engine, bus
    finally:
        engine.finish()
        log.close()
        bus.shutdown()


def _logged_ids(path: Path) -> list[int]:
    """The ids of the frames in a log's ``/can`` topics (a log without a complete tick too)."""
    from bus_sim.mcaplog.frames import iter_frames
    from bus_sim.mcaplog.reader import McapFile

    with contextlib.closing(McapFile(str(path))) as mf:
        return [f.arbitration_id for f in iter_frames(mf)]


def _sent(bus: _Bus) -> list[bytes]:
    return [bytes(m.data) for m in bus.sent if m.arbitration_id == 0]


def test_the_master_resets_a_node_stopped_again_after_its_rejoin_at_once(tmp_path):
    stopped = CODEC.encode("Heartbeat", 3, {"NodeState": 4})
    booted = CODEC.encode("Heartbeat", 3, {"NodeState": 0})
    with _engine(tmp_path) as (engine, bus):
        engine.begin(5, 5 * engine.dt_h)
        bus.inbox = [stopped, stopped]  # its heartbeat twice before the reset took effect
        assert engine.recv(0.0) is None and engine.recv(0.0) is None
        assert _sent(bus) == [b"\x81\x03"]
        engine.begin(6, 6 * engine.dt_h)
        bus.inbox = [booted]
        assert engine.recv(0.0) is None and _sent(bus)[-1] == b"\x01\x03"  # rejoin: start
        engine.begin(7, 7 * engine.dt_h)  # stopped again (a forged stop) 2 ticks later
        bus.inbox = [stopped]
        engine.recv(0.0)
        assert _sent(bus)[-1] == b"\x81\x03"  # at once: before, not within 10 ticks
        engine.begin(9, 9 * engine.dt_h)  # no boot-up since: the reset is outstanding
        bus.inbox = [stopped]
        engine.recv(0.0)
        assert _sent(bus).count(b"\x81\x03") == 2
        engine.begin(17, 17 * engine.dt_h)  # 10 ticks later: retried
        bus.inbox = [stopped]
        engine.recv(0.0)
        assert _sent(bus).count(b"\x81\x03") == 3
        assert engine.nmt.awaiting() == [3]


def test_a_pre_operational_heartbeat_is_a_start_up_tail_in_tick_0_and_started_after(tmp_path):
    pre_op = CODEC.encode("Heartbeat", 2, {"NodeState": 0x7F})
    with _engine(tmp_path) as (engine, bus):
        engine.begin(0, 0.0)
        bus.inbox = [pre_op]
        assert engine.recv(0.0) is None and _sent(bus) == []  # sent before the run's start
        engine.begin(1, engine.dt_h)
        bus.inbox = [pre_op]
        assert engine.recv(0.0) is None and _sent(bus) == [b"\x01\x02"]


def test_run_end_goes_out_once_to_node_processes_only_and_is_not_logged(tmp_path):
    with _engine(tmp_path, processes=False) as (engine, bus):
        engine.begin(3, 3 * engine.dt_h)
    assert [m for m in bus.sent if m.arbitration_id == RUN_END_ID] == []
    with _engine(tmp_path) as (engine, bus):
        engine.begin(3, 3 * engine.dt_h)
        cmd = CODEC.encode("Cmd", 1, {"PowerSetpoint": 0.1, "Mode": 1}, counter=3)
        engine.account(cmd, 3, 30.0, True)  # a tick in the log
        engine.finish(1)  # interrupted
    ends = [bytes(m.data) for m in bus.sent if m.arbitration_id == RUN_END_ID]
    assert ends == [bytes([3, 0, 0, 0, 1, 0, 0, 0])]  # once (the second finish: no more)
    assert _logged_ids(tmp_path / "e.mcap") == [0x281]  # the tick's Cmd; no RunEnd


def test_answers_to_stale_syncs_are_dropped_counted_and_never_logged(tmp_path):
    with _engine(tmp_path) as (engine, bus):
        engine.answer_ticks = True  # lockstep with node processes
        engine.begin(20, 20 * engine.dt_h)
        engine.nmt.stopped.add(3)  # the master stopped node 3 (lost)
        old = [CODEC.encode("Cmd", 3, {"PowerSetpoint": 0.1, "Mode": 1}, counter=17)]
        late = CODEC.encode("Cmd", 2, {"PowerSetpoint": 0.1, "Mode": 1}, counter=19)
        now = CODEC.encode("Cmd", 1, {"PowerSetpoint": 0.1, "Mode": 1}, counter=20)
        bus.inbox = [*old, late, now]
        got = [engine.recv(0.0) for _ in range(3)]
        assert all(m is not None for m in got)
        decoded = [engine.account(m, 20, 200.0, True) for m in got]
        assert [d is None for d in decoded] == [True, True, False]
        result = engine.result
        assert result.stale_answers == 2 and result.frame_counts["Cmd"] == 1
        assert result.sim_node_drops == {3: {"stale_answer": 1}, 2: {"stale_answer": 1}}
    events = [r for r in _events(tmp_path / "e.mcap") if r["kind"] == "stale_answer"]
    assert [(r["node"], r["detail"]["why"], r["detail"]["counter"]) for r in events] == [
        (3, "stopped", 1),
        (2, "tick", 3),
    ]
    assert _logged_ids(tmp_path / "e.mcap") == [0x281]


def test_in_process_runs_keep_every_answer(tmp_path):
    """Without node processes (stop_lost off) nothing is judged stale: logs as before."""
    with _engine(tmp_path, processes=False) as (engine, bus):
        engine.begin(20, 20 * engine.dt_h)
        bus.inbox = [CODEC.encode("Cmd", 2, {"PowerSetpoint": 0.1, "Mode": 1}, counter=19)]
        assert engine.account(engine.recv(0.0), 20, 200.0, True) is not None
        assert engine.result.stale_answers == 0


@pytest.mark.parametrize("profile", ["classic", "fd"])
def test_run_end_is_authenticated_under_the_network_key(profile):
    from dbc.secoc import keys as K
    from dbc.secoc.endpoint import SecocEndpoint

    ring = K.simulation_keys(0, K.all_keys([1, 2]))
    sim = SecocEndpoint(profile, ring, node_id=None, node_ids=[1, 2], epoch=1)
    node = SecocEndpoint(
        profile, ring.subset(K.node_keys(1, [2]), "1"), node_id=1, node_ids=[1, 2],
        neighbours=[2], epoch=1,
    )  # fmt: skip
    for t in range(6):
        sim.start_tick(t)
        node.verify(sim.protect(CODEC.encode("Sync", None, {"Tick": t, "PeriodMs": 10000})))
    plain = run_end_frame(5, RUN_COMPLETED)
    wire = sim.protect(plain)
    assert (
        wire is not None
        and wire.is_fd == (profile == "fd")
        and bytes(wire.data) != bytes(plain.data)
    )
    forged = can.Message(
        arbitration_id=RUN_END_ID, data=bytes(wire.data), is_extended_id=False, is_fd=wire.is_fd
    )
    forged.data[-1] ^= 1
    assert node.verify(forged) is None and node.drops["bad_mac"] == 1
    assert node.verify(plain) is None  # the plain frame is no secured one
    back = node.verify(wire)
    assert back is not None and bytes(back.data) == bytes(plain.data)
    assert node.verify(wire) is None and node.drops["stale_freshness"] == 1  # a replay


def test_a_nodes_fault_layer_passes_run_end_after_its_node_loss():
    text = shipped("case1").read_text() + '\n[[faults]]\nkind = "node_loss"\nnode = 2\nt_h = 0\n'
    layer = NodeFaultLayer(loads_scenario(text, source="x", name="lossy"), 2)
    assert layer.rx(CODEC.encode("Sync", None, {"Tick": 0, "PeriodMs": 10000})) == []
    assert layer.dead
    end = run_end_frame(9, RUN_COMPLETED)
    assert layer.rx(end) == [end]


def test_the_example_dut_boots_held_and_ends_on_run_end():
    from hil_scenarios.node_params import node_params

    path = Path(__file__).resolve().parent.parent / "examples" / "dut_node.py"
    spec = importlib.util.spec_from_file_location("dut_node_life", path)
    dut = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(dut)
    params = node_params(SCENARIO, 3)
    assert params["frames"]["listen"]["RunEnd"] == RUN_END_ID
    node = dut.Node(params, dut.Frames(dut.DBC))
    assert RUN_END_ID in node.hears
    # a reset before its first Start: boot-up, still pre-operational (held)
    assert [bytes(m.data) for m in node.on_frame(nmt_frame(NmtCommand.RESET_COMMUNICATION, 0))] == [
        b"\x00"
    ]
    assert node.state == dut.PRE_OPERATIONAL and not node.started
    node.on_frame(nmt_frame(NmtCommand.START, 0))
    node.on_frame(nmt_frame(NmtCommand.RESET_NODE, 3))
    assert node.state == dut.OPERATIONAL  # started once: self-starting
    assert not node.ended
    node.on_frame(run_end_frame(4, RUN_COMPLETED))
    assert node.ended and node.drops == {}
