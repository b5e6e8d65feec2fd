"""The simulated CAN bus hosted by the simulator, the nodes in processes of their own:
:func:`run_simbus_processes` (``bess-hil run --processes -i simbus``; with
``start_nodes=False``, ``bess-hil sim -i simbus -c ENDPOINT`` against nodes started by hand).

The simulator's process hosts the medium (:class:`bus_sim.simnet.MediumHost` on
``ipc://<private temporary directory>/simbus``, or on the given channel) and every node joins
it with ``bess-hil node -i simbus -c ENDPOINT``: each is a controller of its own on the wire
(:class:`bus_sim.simnet.RemoteSimBus`, its acceptance filters the frames the node listens to).

1. Start-up relayed by the host, no wire yet (:class:`bus_sim.simnet.RelayBus`; the boot-up
   wait, :func:`bus_sim.core.bootup.wait_for_boot_ups`: reset, boot-ups, start, the frames
   with their senders' timestamps as on the zmq proxy; a thread of the host welcomes the
   nodes while they start, then this one serves them),
   until every node has answered the "start" (the host's barrier, then a short quiet time):
   nothing of it is logged.
2. The run on a fresh lockstep medium at bus time 0, the nodes' controllers attached in node
   order and the simulator's last, exactly as :func:`bus_sim.runners.simbus_lockstep.run_simbus`
   lays out its wire, driven by the same clock
   (:class:`bus_sim.core.wireclock.WireLockstepClock`): a tick is one slot; when the wire has
   delivered a Sync (or an NMT command) the host waits until every node that got it has
   answered (the barrier, :mod:`bus_sim.simnet.host`), and their answers compete in the same
   slot's arbitration. So the log's frames, their order and timestamps equal the in-process
   run's (tests/test_simbus_processes.py); wire faults (``wire_error``) are the medium's.
3. The end of the run (``RunEnd``) is handed to the nodes past the wire (the wire's figures
   end with the last tick, as in-process); the node processes exit, their reports are merged
   (drops per node, max |xi|, SecOC counts), as with ``run --processes``.

In real time (``realtime``: ``run --processes --realtime -i simbus``, ``sim --realtime -i
simbus`` against ``node --realtime`` processes) step 1 is the same; the run is on a medium of
the host's wall clock (:class:`bus_sim.runners.simbus_realtime.WallWire`, as in-process real
time: a frame delivered when its last bit has left the wire, arbitration, error frames,
TEC/REC, bus-off, ``wire_error``, the load per second of wall time on ``/sim/bus/wall``),
the host's thread offering the nodes' frames as they come (no barrier: each node on its own
timer) and the simulator on :class:`bus_sim.core.realtime.RealtimeClock` (:func:`_run_wall`).
"""

from __future__ import annotations

import copy
import sys
from contextlib import ExitStack
from typing import TYPE_CHECKING

import can

from bus_sim.core.bootup import wait_for_boot_ups
from bus_sim.core.engine import TickEngine
from bus_sim.core.liveness import LostNode
from bus_sim.core.realtime import (
    REALTIME_SWITCH_S,
    RealtimeClock,
    RealtimeOptions,
    parse_node_stats,
)
from bus_sim.core.secured import SecurityContext
from bus_sim.core.wireclock import WireLockstepClock
from bus_sim.logs.runlog import RunLog
from bus_sim.runners.buses import progress_bar, run_info
from bus_sim.runners.lifetime import run_tmpdir
from bus_sim.runners.node_report import merge_reports, read_report
from bus_sim.runners.processes import (
    NodeProcess,
    default_sync_timeout,
    exit_description,
    master_bus,
    start_nodes,
    stop_nodes,
    wait_for_boot,
)
from bus_sim.runners.result import RunResult
from bus_sim.runners.simbus_lockstep import (
    FRAMES_PER_MESSAGE,
    SIGNALS_MAX_NODES,
    WIRE_CHANNEL,
    WireReport,
    cycle_s,
)
from bus_sim.runners.simbus_realtime import WallWire
from bus_sim.runners.wire_faults import apply as apply_wire_faults
from bus_sim.simbus import Medium, SimBus
from bus_sim.simnet import HostError, MediumHost, RelayBus, RemoteController, is_remote
from dbc.errors import BusError
from dbc.layout import RUN_END_ID

if TYPE_CHECKING:
    from hil_scenarios.model import Scenario

#: Wall seconds the host goes on serving the start-up medium after every node answered the
#: "start": a heartbeat a node process had under way meanwhile lands there, not in the run.
QUIET_S = 0.1


def private_endpoint(directory: str) -> str:
    """The host's endpoint in a private temporary directory."""
    return f"ipc://{directory}/simbus"


class RemoteNodes:
    """The node processes' side of :class:`WireLockstepClock` (as
    :class:`bus_sim.runners.simbus_lockstep.WireNodes` is the in-process nodes'): before each
    tick the frames the clients sent between slots are taken (``on_tick`` first); the offered
    wire time of a tick (the simulator's and the clients'); the congestion flag, which the host
    applies to the clients' answers."""

    def __init__(self, host: MediumHost, sims: list[SimBus], on_tick=None) -> None:
        self.host = host
        self.sim_buses = sims
        self.on_tick = on_tick
        self.plant_out: list = []  # no plant channel across processes
        self.tick = 0
        self._flushed = 0

    @property
    def congested(self) -> bool:
        return self.host.congested

    @congested.setter
    def congested(self, value: bool) -> None:
        self.host.congested = value

    @property
    def overwritten(self) -> int:
        return self.host.overwritten + self._flushed

    def new_tick(self) -> None:
        if self.on_tick is not None:
            self.on_tick(self.tick)
        self.tick += 1
        self.host.pump(0.0)
        if self.host.congested:
            medium = self.host.medium
            assert medium is not None  # the run's lockstep medium
            before = medium.pending
            for bus in self.sim_buses:
                bus.flush_tx_buffer()
            self._flushed += before - medium.pending

    def take_offered(self) -> list[float]:
        out = []
        for bus in self.sim_buses:
            out.append(bus.offered_s + self.host.offered_s)
            bus.offered_s = 0.0
            self.host.offered_s = 0.0
        return out


def run_simbus_processes(
    scenario: Scenario,
    log_path: str,
    *,
    channel: str | None = None,
    estimator: str | None = None,
    progress=False,
    key_file: str | None = None,
    reply_timeout_s: float = 5.0,
    startup_timeout_s: float = 60.0,
    sync_timeout_s: float | None = None,
    start_nodes_here: bool = True,
    notify=None,
    signals: bool | None = None,
    realtime: RealtimeOptions | None = None,
) -> RunResult:
    """Lockstep on the simulated bus hosted here, nodes in processes (module docstring);
    ``realtime`` (a :class:`bus_sim.core.realtime.RealtimeOptions`): the hosted wire on the
    wall clock, the nodes on their own timers (``bess-hil node --realtime``).

    ``channel``: the host's endpoint (``ipc://PATH`` or ``tcp://HOST:PORT``; default a
    private ``ipc://`` one; given without ``start_nodes_here``, the nodes started by hand
    join it). Messages about the nodes go to ``notify(line)`` and the result's ``messages``.
    """
    if channel is not None and not is_remote(channel):
        raise BusError(
            f"-i simbus -c {channel}: node processes join the simulator's wire at an endpoint; "
            "give -c ipc://PATH or tcp://HOST:PORT (or no -c with run --processes)"
        )
    if channel is None and not start_nodes_here:
        raise BusError(
            "-i simbus with bess-hil sim: give the endpoint the nodes join, -c ipc://PATH or "
            "tcp://HOST:PORT (bess-hil node -i simbus -c the same)"
        )
    messages: list[str] = []

    def say(line: str) -> None:
        messages.append(line)
        if notify is not None:
            notify(line)

    if signals is None:
        signals = scenario.n <= SIGNALS_MAX_NODES
    kind = estimator or scenario.estimator.kind
    slot_s = cycle_s(scenario)
    bitrate = scenario.timing.bitrate
    with ExitStack() as stack:
        if channel is None:
            channel = private_endpoint(stack.enter_context(run_tmpdir("bess-hil-simbus-")))

        def on_silent(rc: RemoteController) -> None:
            say(
                f"bess-hil: {rc.name} did not answer within {reply_timeout_s:g} s; the wire "
                "goes on without waiting for it until it answers again"
            )

        try:
            host = MediumHost(channel, channel=WIRE_CHANNEL, bitrate=bitrate,
                              reply_timeout_s=reply_timeout_s, on_silent=on_silent)  # fmt: skip
        except HostError as exc:
            raise BusError(f"-i simbus: {exc}") from exc
        stack.callback(host.close)
        host.keep_unsent = scenario.communication.event
        security = SecurityContext.for_run(scenario, key_file)
        nodes: list[NodeProcess] = []
        early: dict[int, int] = {}
        log: RunLog | None = None
        reports_dir = None
        period_h = scenario.timing.period_h

        def report(node: NodeProcess, tick: int) -> None:
            code = node.proc.returncode
            early[node.node_id] = code
            node.exited_at_tick = tick
            say(
                f"bess-hil: node {node.node_id} (pid {node.pid}) exited with "
                f"{exit_description(code)} at tick {tick}; the others carry on"
            )
            for line in node.stderr_text().strip().splitlines()[-3:]:
                say(f"  node {node.node_id}: {line}")
            if log is not None:
                log.event(tick * period_h, "process_exit", node.node_id,
                          returncode=code, pid=node.pid)  # fmt: skip

        if start_nodes_here:
            if sync_timeout_s is None:
                sync_timeout_s = default_sync_timeout(scenario, reply_timeout_s, realtime)
            extra = realtime.node_args() if realtime is not None else []
            extra += ["--sync-timeout", repr(sync_timeout_s)]
            if key_file is not None:
                extra += ["--key-file", str(key_file)]
            reports_dir = stack.enter_context(run_tmpdir("bess-hil-reports-"))
            host.start()  # the host's thread welcomes the nodes while the others start
            nodes = start_nodes(
                str(scenario.source), scenario.node_ids,
                ["-i", "simbus", "-c", channel, "--bus-kwargs", f"ready_timeout={startup_timeout_s}"],
                stack, kind, extra, reports_dir=reports_dir,
            )  # fmt: skip
            # this thread serves the nodes from here on: the start-up's frames go out at once
            # (a starved thread of the host would hold the reset back behind own boot-ups)
            host.stop()
            sim_boot = RelayBus(host)  # the start-up: relayed, with the senders' timestamps
            stack.callback(sim_boot.shutdown)
            wait_for_boot(master_bus(sim_boot, security, stack), nodes, startup_timeout_s, report)
        else:
            sim_boot = RelayBus(host)
            stack.callback(sim_boot.shutdown)
            wait_for_boot_ups(master_bus(sim_boot, security, stack), scenario.node_ids,
                              startup_timeout_s)  # fmt: skip
        if realtime is not None:
            sim_boot.shutdown()  # the nodes run on their own timers from the "start" on
            return _run_wall(
                scenario, log_path, realtime, host, stack, nodes, early, messages, say, report,
                kind=kind, channel=channel, security=security, progress=progress,
            )  # fmt: skip
        host.settle(reply_timeout_s)  # every node has taken the "start"
        while sim_boot.recv(QUIET_S) is not None:
            pass  # a heartbeat under way meanwhile: the start-up's, not the run's
        sim_boot.shutdown()
        medium = Medium(WIRE_CHANNEL, bitrate=bitrate, clock="lockstep")
        host.use(medium)
        sim = SimBus(WIRE_CHANNEL, medium=medium, receive_own_messages=True, tx_fifo=True,
                     name="simulator")  # fmt: skip  # joined last: the last receiver
        stack.callback(sim.shutdown)
        info = run_info(scenario, "simbus", WIRE_CHANNEL, "lockstep, processes", kind)
        info["bitrate"] = bitrate
        info["cycle_ms"] = slot_s * 1e3
        info["endpoint"] = channel
        if security is not None:
            info["security"] = security.record()
        log = RunLog(log_path, scenario, info, frames_per_message=FRAMES_PER_MESSAGE,
                     signals=signals)  # fmt: skip
        stack.callback(log.close)
        engine = TickEngine(scenario, sim, log=log, channel=WIRE_CHANNEL, security=security)
        engine.nmt.stop_lost = True
        wire: list[can.Message] = []
        sim_layer = engine.layer

        def on_sim(msg: can.Message) -> None:
            if msg.is_error_frame:
                return
            if msg.is_rx:
                wire.extend(sim_layer.rx(msg))
            else:
                wire.append(msg)

        sim.set_listener(on_sim)
        apply_wire_faults(medium, scenario, slot_s)

        def tick_hook(tick: int) -> None:
            for node in nodes:
                if node.node_id not in early and node.proc.poll() is not None:
                    report(node, tick)

        remote = RemoteNodes(host, [sim], tick_hook)
        reports = [WireReport(medium.stats, slot_s)]
        clock = WireLockstepClock([medium], wire, slot_s, progress=progress_bar(progress, scenario),
                                  nodes=remote, reports=reports)  # fmt: skip
        result = clock.run(engine)
        # the end of the run (RunEnd) reaches the nodes past the wire, as the start-up did:
        # the wire's figures end with the last tick, as the in-process run's
        for msg in medium.pending_of(sim):
            if msg.arbitration_id == RUN_END_ID:
                host.broadcast(msg)
        sim.flush_tx_buffer()  # taken off the wire unsent (not a dropped frame)
        result.log_path = log_path
        result.timeouts = clock.late_cmds
        reports[0].overwritten = remote.overwritten
        if host.timeouts:
            say(f"bess-hil: simulated bus: {host.timeouts} answers not acknowledged in time")
        stop_nodes(nodes)
        node_reports = {}
        for node in nodes:
            rep = read_report(node.report_path) if node.report_path else None
            if rep is not None:
                node_reports[node.node_id] = rep
        merge_reports(node_reports, result, scenario, log=log, security=security)
        if security is not None:
            result.security = security.summary()
            missing = sorted(set(scenario.node_ids) - set(node_reports))
            if missing:
                result.security["unreported_nodes"] = missing
        log.close()
        run = RunResult(
            result=result, nodes=nodes, interface="simbus", channel=WIRE_CHANNEL,
            server_url=channel, early_exits=early, processes=True, messages=messages,
        )  # fmt: skip
        run.bus = reports
        return run


class HostedSimulatorBus(SimBus):
    """The simulator's controller on the hosted wall-clock wire. The end of the run (``RunEnd``)
    reaches the nodes past the wire, as the start-up did: the engine leaves the wire right
    after sending it, and on an overloaded wire it would wait behind every node's frames."""

    def __init__(self, host: MediumHost, medium: Medium) -> None:
        super().__init__(medium.channel, medium=medium, name="simulator")
        self._host = host

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == RUN_END_ID and not msg.is_extended_id:
            self._host.broadcast(copy.copy(msg))
            return
        super().send(msg, timeout)


def _run_wall(
    scenario: Scenario,
    log_path: str,
    realtime: RealtimeOptions,
    host: MediumHost,
    stack: ExitStack,
    nodes: list[NodeProcess],
    early: dict[int, int],
    messages: list[str],
    say,
    report,
    *,
    kind: str,
    channel: str,
    security: SecurityContext | None,
    progress,
) -> RunResult:
    """The run of :func:`run_simbus_processes` in real time, after the start-up: the host's
    medium on the wall clock (:class:`bus_sim.runners.simbus_realtime.WallWire`: delivery when
    the last bit has left the wire, arbitration, error frames, TEC/REC, bus-off, the scenario's
    ``wire_error`` faults, the load per second of wall time to ``/sim/bus/wall``); the host's
    thread serves the node processes, each on its own timer (no barrier); the simulator on
    :class:`bus_sim.core.realtime.RealtimeClock`."""
    wire = WallWire(scenario, realtime, WIRE_CHANNEL)
    medium = wire.medium
    host.use(medium)  # every node a controller of its own, attached in node order
    host.start()  # the host's thread takes the nodes' frames as they come (closed with it)
    sim = HostedSimulatorBus(host, medium)
    stack.callback(sim.shutdown)
    info = run_info(scenario, "simbus", WIRE_CHANNEL, "realtime, processes", kind, realtime)
    info.update(wire.info)
    info["endpoint"] = channel
    if security is not None:
        info["security"] = security.record()
    log = RunLog(log_path, scenario, info)
    stack.callback(log.close)
    engine = TickEngine(scenario, sim, log=log, channel=WIRE_CHANNEL, security=security)
    engine.nmt.stop_lost = True  # a lost node process is sent NMT stop (no ghosts)

    def exited(node: NodeProcess, tick: int) -> None:
        report(node, tick)
        log.event(tick * scenario.timing.period_h, "process_exit", node.node_id,
                  returncode=node.proc.returncode, pid=node.pid)  # fmt: skip

    def on_lost(lost: LostNode) -> None:
        say(
            f"bess-hil: node {lost.node} lost at tick {lost.tick} "
            f"(t = {lost.t_h:.4f} h): last heard at tick {lost.last_heard}"
        )

    clock = RealtimeClock(realtime, on_lost=on_lost, progress=progress_bar(progress, scenario))

    def on_tick(k: int) -> None:
        wire.on_tick(k, engine, clock)  # the ticks and wire faults; the load windows logged
        for node in nodes:
            if node.node_id not in early and node.proc.poll() is not None:
                exited(node, k)

    clock.on_tick = on_tick
    switch = sys.getswitchinterval()
    sys.setswitchinterval(REALTIME_SWITCH_S)  # threads wait for the GIL 0.5 ms, not 5
    try:
        result = clock.run(engine)
    finally:
        sys.setswitchinterval(switch)
    result.log_path = log_path
    rt_report = clock.report
    assert rt_report is not None  # made by run()
    stop_nodes(nodes)  # they exit on the RunEnd; their reports are written as they do
    node_reports = {}
    for node in nodes:
        rep = read_report(node.report_path) if node.report_path else None
        if rep is not None:
            node_reports[node.node_id] = rep
        rt_report.nodes[node.node_id].timer = parse_node_stats(node.stderr_text())
    merge_reports(node_reports, result, scenario, log=log, security=security)
    if security is not None:
        result.security = security.summary()
        missing = sorted(set(scenario.node_ids) - set(node_reports))
        if missing:
            result.security["unreported_nodes"] = missing
    rt_report.log_overload(log, result.end_h(scenario))
    log.close()
    run = RunResult(
        result=result, nodes=nodes, lost=clock.lost_nodes, interface="simbus",
        channel=WIRE_CHANNEL, server_url=channel, early_exits=early, realtime=rt_report,
        processes=True, messages=messages,
    )  # fmt: skip
    run.bus = [wire.report()]
    return run
