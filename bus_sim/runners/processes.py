"""Every node its own ``bess-hil node`` process; the simulator in this one.

:func:`run_processes`

1. when the interface is ``zmq`` (the default) and no channel is given (``-c``), starts a
   ZeroMQ proxy (:class:`bus_sim.zmqbus.Broker`, a thread of this process) on an ``ipc://``
   endpoint in a private temporary directory (with ``start_broker=True`` on the given
   channel, e.g. ``tcp://127.0.0.1:PORT``; otherwise a given channel's broker must be
   running); when the interface is ``remote`` and no server URL is given, starts a
   python-can-remote server (``python -m can_remote``, a python-can virtual bus behind a
   websocket) bound to 127.0.0.1 on ``remote_port`` (default: a free port), and stops it at the
   end; any other interface (e.g. ``socketcan`` on ``vcan0``) is used as given;
2. starts one ``bess-hil node`` process per scenario node on that bus (their stderr goes to a
   temporary file, printed in the summary); each applies its own faults in its bus layer
   (:class:`bus_sim.core.faultbus.NodeFaultLayer`);
3. drives the tick engine in this process: waits for every node's boot-up announcement, then the
   lockstep clock with lost-node detection or the real-time clock, with the MCAP run log;
4. polls the node processes every tick: a process that exits is reported with its exit code
   (``process_exit`` event in the log) and the run carries on with the others (the simulator
   declares the node lost after ``silence_ticks`` silent ticks);
5. always, also on an error or Ctrl-C: the nodes are sent the end of the run (``RunEnd``,
   bus_sim/core/nmt_master.py: they exit by themselves), a node process still running after
   :data:`SELF_EXIT_S` gets SIGTERM (SIGKILL after a grace period), the server stopped, the log
   finished.

No child outlives this process, however it ends (SIGKILL included): every child is started
with the Linux parent-death signal SIGKILL (:mod:`bus_sim.runners.lifetime`: a node whose bus
server died with the run may take seconds to end cleanly, and nobody is left to read its
report), and the nodes also watch their parent id and stop transmitting on Sync silence (the
portable fallback).

Messages about node processes (an early exit, a detected loss) are lines handed to
``notify`` as they happen and kept in :attr:`RunResult.messages`; the runner prints nothing
(the command line prints them on stderr).

:func:`run_external` is steps 3 and 5 alone, for ``bess-hil sim``: the simulator against
nodes someone else started (``bess-hil node`` processes, or any program on the bus).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from contextlib import ExitStack
from dataclasses import dataclass
from typing import Any

from bus_sim.core.bootup import wait_for_boot_ups
from bus_sim.core.engine import TickEngine
from bus_sim.core.faultbus import FaultBus
from bus_sim.core.liveness import LostNode
from bus_sim.core.lockstep import LockstepClock
from bus_sim.core.realtime import RealtimeClock, parse_node_stats
from bus_sim.core.secured import SecurityContext
from bus_sim.logs.runlog import RunLog
from bus_sim.runners.buses import (
    LossCountingBus,
    bus_cli_args,
    open_bus,
    progress_bar,
    run_info,
)
from bus_sim.runners.capabilities import refusal, run_mode
from bus_sim.runners.channels import DEFAULT_HARDWARE_CHANNEL
from bus_sim.runners.lifetime import pdeathsig_preexec, run_tmpdir
from bus_sim.runners.node_report import merge_reports, read_report
from bus_sim.runners.result import RunResult
from dbc.errors import BusError, RunError

BESS_HIL = [sys.executable, "-m", "bus_sim"]
#: Seconds a node process gets to exit after SIGTERM before it is killed.
TERM_GRACE_S = 10.0
#: Seconds a node process gets to exit by itself at the end of a run (on RunEnd) before SIGTERM.
SELF_EXIT_S = 2.0


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout_s: float = 15.0, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RunError(f"python-can-remote server exited with code {proc.returncode}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise RunError(f"python-can-remote server did not listen on 127.0.0.1:{port}")


class RemoteServer:
    """A python-can-remote server on 127.0.0.1 hosting a virtual bus; a context manager."""

    def __init__(self, port: int | None = None, bitrate: int | None = None) -> None:
        try:
            import can_remote  # noqa: F401
        except ImportError as exc:
            raise BusError(
                "interface remote: python-can-remote is not installed (pip install "
                "python-can-remote), or give a server URL with -c"
            ) from exc
        self.port = port or free_port()
        self.url = f"ws://127.0.0.1:{self.port}/"
        cmd = [sys.executable, "-m", "can_remote", "-i", "virtual",
               "-c", f"bess-hil-{uuid.uuid4().hex[:8]}", "-H", "127.0.0.1", "-p", str(self.port)]  # fmt: skip
        if bitrate:
            cmd += ["-b", str(bitrate)]
        self.proc = subprocess.Popen(
            cmd,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
            preexec_fn=pdeathsig_preexec(signal.SIGKILL),  # dies with us
        )
        try:
            wait_port(self.port, proc=self.proc)
        except BaseException:
            self.stop()
            raise

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def __enter__(self) -> RemoteServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


@dataclass
class NodeProcess:
    node_id: int
    proc: subprocess.Popen
    stderr_path: str
    exited_at_tick: int | None = None  # tick during which it was seen to have exited early
    stderr: str | None = None  # its whole stderr, kept once it has exited
    report_path: str | None = None  # where it writes its report at exit (node_report.py)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def stderr_text(self) -> str:
        if self.stderr is not None:
            return self.stderr
        try:
            with open(self.stderr_path, encoding="utf-8", errors="replace") as fh:
                text = fh.read()
        except OSError:
            return ""
        if self.proc.poll() is not None:
            self.stderr = text
        return text


def exit_description(code: int | None) -> str:
    if code is None:
        return "still running"
    if code < 0:
        try:
            return f"exit code {code} ({signal.Signals(-code).name})"
        except ValueError:
            return f"exit code {code}"
    return f"exit code {code}"


def start_nodes(
    scenario_path: str,
    node_ids,
    bus_args: list[str],
    stack: ExitStack,
    estimator: str | None = None,
    extra_args: list[str] | None = None,
    reports_dir: str | None = None,
) -> list[NodeProcess]:
    """One ``bess-hil node`` process per id of ``node_ids``, each writing its report
    (bus_sim/runners/node_report.py) into ``reports_dir`` at exit when one is given."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    tmpdir = stack.enter_context(run_tmpdir("bess-hil-nodes-"))
    nodes: list[NodeProcess] = []
    stack.callback(stop_nodes, nodes)
    for nid in node_ids:
        cmd = [*BESS_HIL, "node", "--node-id", str(nid), scenario_path, *bus_args]
        cmd.append("--die-with-parent")
        if estimator:
            cmd += ["--estimator", estimator]
        cmd += list(extra_args or [])
        report_path = None
        if reports_dir is not None:
            report_path = os.path.join(reports_dir, f"node{nid}.json")
            cmd += ["--report", report_path]
        err_path = os.path.join(tmpdir, f"node{nid}.err")
        with open(err_path, "wb") as err:
            proc = subprocess.Popen(
                cmd,
                stdout=subprocess.DEVNULL,
                stderr=err,
                env=env,
                preexec_fn=pdeathsig_preexec(signal.SIGKILL),  # ends with us, at once
            )
        nodes.append(NodeProcess(nid, proc, err_path, report_path=report_path))
    return nodes


def stop_nodes(
    nodes: list[NodeProcess], grace_s: float = TERM_GRACE_S, exit_s: float = SELF_EXIT_S
) -> None:
    """Wait up to ``exit_s`` for the node processes to exit by themselves (they do on the
    simulator's end of the run, ``RunEnd``, within :data:`SELF_EXIT_S`), then SIGTERM those still
    running and SIGKILL those running ``grace_s`` after that."""
    deadline = time.monotonic() + exit_s
    for node in nodes:
        try:
            node.proc.wait(max(deadline - time.monotonic(), 0.0))
        except subprocess.TimeoutExpired:
            pass
    for node in nodes:
        if node.proc.poll() is None:
            node.proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for node in nodes:
        try:
            node.proc.wait(max(deadline - time.monotonic(), 0.01))
        except subprocess.TimeoutExpired:
            node.proc.kill()
            node.proc.wait()
        node.stderr_text()  # kept before its temporary file goes


def wait_for_boot(bus, nodes: list[NodeProcess], timeout_s: float, report) -> None:
    """:func:`wait_for_boot_ups` of node processes; one that exits is reported, not waited for."""
    reported: set[int] = set()

    def gone() -> list[int]:
        out = []
        for node in nodes:
            if node.node_id not in reported and node.proc.poll() is not None:
                report(node, 0)
                reported.add(node.node_id)
                out.append(node.node_id)
        return out

    wait_for_boot_ups(bus, [n.node_id for n in nodes], timeout_s, gone)


def master_bus(bus, security, stack: ExitStack):
    """The simulator's bus for the boot-up wait: ``bus`` itself, or with a SecOC profile on,
    ``bus`` behind the control layer that authenticates the master's NMT commands
    (:meth:`bus_sim.core.secured.SecurityContext.control_layer`); the wrapper is closed with
    ``stack``, the bus by its owner."""
    if security is None:
        return bus
    wrapped = FaultBus(bus, security.control_layer(), owns_bus=False)
    stack.callback(wrapped.shutdown)
    return wrapped


def zmq_broker(channel: str | None, start: bool | None, stack: ExitStack) -> tuple[str, bool]:
    """The channel of the run's ZeroMQ proxy and whether we started it: in a private
    temporary directory (no ``channel``), on ``channel`` (``start``), or one running already."""
    from bus_sim.zmqbus import Broker, BrokerError, ChannelError, private_channel

    if channel and not start:
        return channel, False
    if not channel:
        tmp = stack.enter_context(run_tmpdir("bess-hil-zmq-"))
        channel = private_channel(tmp)
    try:
        broker = stack.enter_context(Broker(channel))
    except (ChannelError, BrokerError) as exc:
        raise BusError(f"-i zmq: {exc}") from exc
    return broker.channel, True


def default_sync_timeout(scenario, reply_timeout_s: float, realtime=None) -> float:
    """The nodes' Sync-silence time (s): 0.8 x the time the simulator takes to declare a node
    lost (``silence_ticks`` reply timeouts in lockstep, periods in real time), at least 1 s.
    A node paused for longer resumes stopped (its stale queue discarded) before it could feed
    its neighbours; a node paused for less is not yet dropped."""
    per_tick = reply_timeout_s if realtime is None else realtime.tick_wall_s(scenario)
    return max(1.0, 0.8 * scenario.timing.silence_ticks * per_tick)


def run_processes(
    scenario,
    log_path: str,
    *,
    interface: str = "zmq",
    channel: str | None = None,
    start_broker: bool | None = None,
    bus_kwargs: dict[str, Any] | None = None,
    remote_port: int | None = None,
    estimator: str | None = None,
    reply_timeout_s: float = 5.0,
    startup_timeout_s: float = 60.0,
    progress=False,
    on_tick=None,
    realtime=None,
    stream=None,
    notify=None,
    sync_timeout_s: float | None = None,
    key_file: str | None = None,
) -> RunResult:
    """Run ``scenario`` with one process per node; see the module docstring.

    ``on_tick(tick, nodes)`` is called every tick (tests kill a process there); ``realtime``
    is a :class:`bus_sim.core.realtime.RealtimeOptions` for the real-time mode (default:
    lockstep). ``sync_timeout_s``: the nodes' ``--sync-timeout`` (default
    :func:`default_sync_timeout`). Messages about node processes go to ``notify(line)`` as they happen (or, given
    a ``stream``, are written to it) and into the result's ``messages``. ``key_file``: the
    SecOC keys of a ``[security]`` run; each node process is given the same file and takes
    its own share of it (default: simulation keys, each node deriving its own).
    """
    messages: list[str] = []

    def say(line: str) -> None:
        messages.append(line)
        if notify is not None:
            notify(line)
        if stream is not None:
            print(line, file=stream)

    bus_kwargs = dict(bus_kwargs or {})
    kind = estimator or scenario.estimator.kind
    with ExitStack() as stack:
        server_url = None
        if interface == "zmq":
            channel, started = zmq_broker(channel, start_broker, stack)
            server_url = channel if started else None
            # a loaded machine may take long to start many node processes: they wait as long
            # for the proxy as we wait for their boot-up
            bus_kwargs.setdefault("ready_timeout", startup_timeout_s)
        if interface == "remote" and not channel:
            server = stack.enter_context(RemoteServer(remote_port))
            channel = server_url = server.url
        refused = refusal(  # the capability table: virtual, or no channel the run can make
            run_mode(True, realtime is not None), interface, () if channel else ("no_channel",)
        )
        if refused is not None:
            raise BusError(refused)
        # zmq and remote made their channel above; the table refuses the others without one
        assert channel is not None
        bus_args = bus_cli_args(interface, channel, bus_kwargs)
        extra = realtime.node_args() if realtime is not None else []
        if sync_timeout_s is None:
            sync_timeout_s = default_sync_timeout(scenario, reply_timeout_s, realtime)
        extra += ["--sync-timeout", repr(sync_timeout_s)]
        if key_file is not None:
            extra += ["--key-file", str(key_file)]
        # the simulator's epoch is taken before the nodes start: they read it from the keys'
        # state (bus_sim/core/secured.py)
        security = SecurityContext.for_run(scenario, key_file)
        reports_dir = stack.enter_context(run_tmpdir("bess-hil-reports-"))
        nodes = start_nodes(
            str(scenario.source), scenario.node_ids, bus_args, stack, kind, extra,
            reports_dir=reports_dir,
        )  # fmt: skip
        by_id = {n.node_id: n for n in nodes}
        early: dict[int, int] = {}
        log: RunLog | None = None

        def report(node: NodeProcess, tick: int) -> None:
            code = node.proc.returncode
            early[node.node_id] = code
            node.exited_at_tick = tick
            say(
                f"bess-hil: node {node.node_id} (pid {node.pid}) exited with "
                f"{exit_description(code)} at tick {tick}; the others carry on"
            )
            tail = node.stderr_text().strip().splitlines()[-3:]
            for line in tail:
                say(f"  node {node.node_id}: {line}")
            if log is not None:
                log.event(tick * scenario.timing.period_h, "process_exit", node.node_id,
                          returncode=code, pid=node.pid)  # fmt: skip

        bus = open_bus(interface, channel, **bus_kwargs)
        stack.callback(bus.shutdown)
        wait_for_boot(master_bus(bus, security, stack), nodes, startup_timeout_s, report)
        mode = ("realtime" if realtime is not None else "lockstep") + ", processes"
        info = run_info(scenario, interface, channel, mode, kind, realtime)
        if security is not None:
            info["security"] = security.record()
        log = RunLog(log_path, scenario, info)
        stack.callback(log.close)

        def tick_hook(tick: int) -> None:
            if on_tick is not None:
                on_tick(tick, by_id)
            for node in nodes:
                if node.node_id not in early and node.proc.poll() is not None:
                    report(node, tick)

        def on_lost(lost: LostNode) -> None:
            say(
                f"bess-hil: node {lost.node} lost at tick {lost.tick} "
                f"(t = {lost.t_h:.4f} h): last heard at tick {lost.last_heard}"
            )

        bar = progress_bar(progress, scenario)
        engine = TickEngine(scenario, bus, log=log, channel=channel, security=security)
        engine.nmt.stop_lost = True  # a lost node process is sent NMT stop (no ghosts)
        clock: LockstepClock | RealtimeClock
        if realtime is None:
            clock = LockstepClock(
                reply_timeout_s, detect=True, on_tick=tick_hook, on_lost=on_lost, progress=bar
            )
        else:
            clock = RealtimeClock(realtime, on_tick=tick_hook, on_lost=on_lost, progress=bar)
        result = clock.run(engine)
        result.log_path = log_path
        # real time: the clock's report, made by run()
        rt_report = clock.report if isinstance(clock, RealtimeClock) else None
        if isinstance(bus, LossCountingBus):  # zmq: the sequence gaps seen by the simulator's bus
            say(f"bess-hil: simulator bus: {bus.summary()}")
        stop_nodes(nodes)  # their reports are written as they exit
        reports = {}
        for node in nodes:
            rep = read_report(node.report_path) if node.report_path else None
            if rep is not None:
                reports[node.node_id] = rep
        merge_reports(reports, result, scenario, log=log, security=security)
        if security is not None:
            result.security = security.summary()
            missing = sorted(set(scenario.node_ids) - set(reports))
            if missing:
                result.security["unreported_nodes"] = missing
        if rt_report is not None:
            for node in nodes:
                rt_report.nodes[node.node_id].timer = parse_node_stats(node.stderr_text())
            rt_report.log_overload(log, result.end_h(scenario))
        log.close()
        return RunResult(
            result=result,
            nodes=nodes,
            lost=clock.lost_nodes,
            interface=interface,
            channel=channel,
            server_url=server_url,
            early_exits=early,
            realtime=rt_report,
            processes=True,
            messages=messages,
        )


def run_external(
    scenario,
    log_path: str,
    *,
    interface: str | None,
    channel: str | None,
    bus_factory=None,
    bus_kwargs: dict[str, Any] | None = None,
    reply_timeout_s: float = 5.0,
    startup_timeout_s: float = 30.0,
    progress=False,
    notify=None,
    key_file: str | None = None,
    realtime=None,
    dut=None,
) -> RunResult:
    """The simulator in this process against nodes started elsewhere (``bess-hil sim``): the
    boot-up wait (bus_sim/core/bootup.py: reset communication, the nodes' boot-ups or
    pre-operational heartbeats, "start"; none logged, so the log equals an in-process run's),
    then the tick engine with the MCAP log, in lockstep (``realtime`` None) or real time (a
    :class:`bus_sim.core.realtime.RealtimeOptions`: the nodes must run ``bess-hil node
    --realtime`` with the same cycle); the bus is closed however the run ends.

    The nodes' life, as with ``run --processes``: a node silent for ``silence_ticks`` is
    declared lost (``heartbeat_loss``; a message to ``notify``) and sent NMT stop, reset when
    heard stopped and started on its boot-up (bus_sim/core/nmt_master.py); answers to stale
    Syncs are dropped and counted (``stale_answer``, bus_sim/core/engine.py); after the last
    tick (or on Ctrl-C or an error) the nodes are sent the end of the run (``RunEnd``).

    ``bus_factory()`` opens the simulator's bus (default: :func:`open_bus` of ``interface``,
    ``channel`` and ``bus_kwargs``; the command line's takes python-can's configuration too).
    The log records ``interface`` and ``channel`` (default ``can0``) in its ``run`` metadata
    and logs the frames on that same channel. A zmq bus's sequence gaps are a message
    (``notify`` and :attr:`RunResult.messages`).

    ``dut``: a :class:`bus_sim.conformance.Conformance` (``sim --dut``): it taps the
    simulator's bus from the start-up on (with SecOC it reads the wire through the DUTs' own
    endpoints), watches the engine's accounting, applies the fault rows at the DUTs on the
    engine's bus (bus_sim/runners/dut_faults.py; counted in the result's ``dut_faults``) and
    judges its DUTs into the log before the log is finished (its ``verdicts``).
    """
    channel = str(channel) if channel is not None else DEFAULT_HARDWARE_CHANNEL
    kind = scenario.estimator.kind
    messages: list[str] = []

    def say(line: str) -> None:
        messages.append(line)
        if notify is not None:
            notify(line)

    if bus_factory is None:

        def bus_factory():
            return open_bus(str(interface), channel, **dict(bus_kwargs or {}))

    security = SecurityContext.for_run(scenario, key_file)
    if dut is not None:  # the DUTs' endpoints, from their own key shares (SecOC)
        dut.secure(security, key_file)
    with ExitStack() as stack:
        bus = bus_factory()
        stack.callback(bus.shutdown)
        wire = bus if dut is None else dut.tap(bus)  # sim --dut: every frame watched
        if wire is not bus:
            stack.callback(wire.shutdown)  # the tap only
        wait_for_boot_ups(master_bus(wire, security, stack), scenario.node_ids, startup_timeout_s)
        mode = ("realtime" if realtime is not None else "lockstep") + ", processes"
        info = run_info(scenario, interface or "", channel, mode, kind, realtime)
        if security is not None:
            info["security"] = security.record()
        log = stack.enter_context(RunLog(log_path, scenario, info))
        engine = TickEngine(scenario, wire, log=log, channel=channel, security=security)
        engine.nmt.stop_lost = True  # nodes of their own: lost ones stopped, told the end
        if dut is not None:
            dut.attach(engine, realtime is not None)

        def on_lost(lost: LostNode) -> None:
            say(
                f"bess-hil: node {lost.node} lost at tick {lost.tick} "
                f"(t = {lost.t_h:.4f} h): last heard at tick {lost.last_heard}"
            )

        clock: LockstepClock | RealtimeClock
        bar = progress_bar(progress, scenario)
        if realtime is None:
            clock = LockstepClock(reply_timeout_s, detect=True, on_lost=on_lost, progress=bar)
        else:
            clock = RealtimeClock(realtime, on_lost=on_lost, progress=bar)
        result = clock.run(engine)
        if isinstance(clock, RealtimeClock) and clock.report is not None:
            clock.report.log_overload(log, result.end_h(scenario))  # its own late firings
        if dut is not None:  # judged into the log while it is open
            dut.finish(log, clock.lost_nodes)
            result.dut_faults = dut.fault_counts()
    result.log_path = log_path
    if result.security is not None:  # nodes started elsewhere report to nobody
        result.security["unreported_nodes"] = list(scenario.node_ids)
    if hasattr(bus, "frames_lost"):  # zmq: the sequence gaps this bus saw
        say(f"zmq bus: {bus.summary()}")
    return RunResult(
        result=result, interface=interface or "", channel=channel, processes=True,
        messages=messages, lost=clock.lost_nodes,
        realtime=clock.report if isinstance(clock, RealtimeClock) else None,
    )  # fmt: skip
