"""Every node in this process: each its own python-can bus (behind its fault layer) and thread.

:func:`run_inprocess` opens one bus per node and one for the simulator on the same channel of
any python-can interface (default: the in-process ``virtual`` interface on a channel private to
the run, logged as ``bess0``: :func:`bus_sim.runners.channels.run_channels`), wraps each node's bus in a :class:`bus_sim.core.faultbus.FaultBus` with the node's
faults, starts a :class:`bms_node.agent.NodeAgent` (lockstep) or
:class:`bms_node.realtime_agent.RealtimeAgent` (real time) per node, drives the
:class:`bus_sim.core.engine.TickEngine` with the clock of the mode and an MCAP
:class:`bus_sim.logs.runlog.RunLog`, and always stops every thread and closes every bus and the log,
also on an error or Ctrl-C.

A ``[security]`` profile or attack faults: one :class:`bus_sim.core.secured.SecurityContext`
for the run (this process holds every party), each node's SecOC endpoint outside its fault
layer and the simulator's in the engine, as on the simulated bus. Event-triggered Est: each
node's bus layer records its state per tick (:class:`bus_sim.runners.node_report.StateTap`),
written to ``/node/state`` when the run ends. On the simulated bus in real time
(:mod:`bus_sim.runners.simbus_realtime`) the run's ``wire`` adds its figures to the run record
and is told of every firing of the real-time clock.
"""

from __future__ import annotations

import sys
import time
from contextlib import ExitStack
from typing import Any, Protocol

from bms_node.agent import NodeAgent
from bms_node.group import run_max_xi
from bms_node.node import BmsNode, NodeConfig
from bms_node.realtime_agent import RealtimeAgent
from bus_sim.core.engine import TickEngine
from bus_sim.core.faultbus import FaultBus, NodeFaultLayer
from bus_sim.core.lockstep import LockstepClock
from bus_sim.core.realtime import REALTIME_SWITCH_S, RealtimeClock, RealtimeOptions
from bus_sim.core.result import BusRunResult
from bus_sim.core.secured import SecurityContext
from bus_sim.logs.runlog import RunLog
from bus_sim.runners.buses import open_bus, progress_bar, run_info
from bus_sim.runners.channels import run_channels
from bus_sim.runners.node_report import StateTap, write_node_state
from bus_sim.runners.result import RunResult
from dbc.errors import RunError


class Wire(Protocol):
    """What a run's wire gives :func:`run_inprocess` (the simulated bus on the wall clock,
    :class:`bus_sim.runners.simbus_realtime.WallWire`): figures for the run record and a
    hook at each firing of the real-time clock."""

    info: dict[str, Any]

    def on_tick(self, k: int, engine: Any, clock: Any) -> None: ...


def run_inprocess(
    scenario,
    log_path: str | None = None,
    *,
    realtime: RealtimeOptions | None = None,
    interface: str = "virtual",
    channel: str | None = None,
    estimator: str | None = None,
    progress=False,
    bus_kwargs: dict[str, Any] | None = None,
    reply_timeout_s: float = 5.0,
    inject=None,
    settle_s: float = 0.2,
    node_layer=NodeFaultLayer,
    bus_factory=None,
    key_file: str | None = None,
    wire: Wire | None = None,
) -> RunResult:
    """Run ``scenario`` with every node a thread of this process; see the module docstring.

    ``node_layer(scenario, node_id)`` makes each node's fault layer (default: the scenario's
    faults, :class:`bus_sim.core.faultbus.NodeFaultLayer`). ``bus_factory(who)`` opens the
    bus of the simulator (``who`` None) or of node ``who`` (default: :func:`open_bus` of
    ``interface`` and ``channel``); every node and the simulator get a bus of their own.
    ``wire``: the simulated bus on the wall clock (real time only): its ``info`` joins the
    log's run record, its ``on_tick(k, engine, clock)`` runs at every firing k.
    """
    bus_kwargs = dict(bus_kwargs or {})
    channel, transport = run_channels(interface, channel)  # logged name, bus channel
    kind = estimator or scenario.estimator.kind
    if bus_factory is None:

        def bus_factory(_who):
            return open_bus(interface, transport, **bus_kwargs)

    security = SecurityContext.for_run(scenario, key_file)
    event = scenario.communication.event
    with ExitStack() as stack:
        sim_bus = bus_factory(None)
        stack.callback(sim_bus.shutdown)
        agents: dict[int, NodeAgent | RealtimeAgent] = {}
        layers: dict[int, NodeFaultLayer] = {}
        taps: dict[int, StateTap] = {}
        for nid in scenario.node_ids:
            node = BmsNode(NodeConfig.from_scenario(scenario, nid, kind))
            layer = layers[nid] = node_layer(scenario, nid)
            outer = layer if security is None else security.node_layer(layer, nid)
            if event:
                outer = taps[nid] = StateTap(outer, node)
            bus = FaultBus(bus_factory(nid), outer)
            stack.callback(bus.shutdown)
            if realtime is None:
                agents[nid] = NodeAgent(node, bus)
            else:
                agents[nid] = RealtimeAgent(node, bus, realtime.cycle_s, realtime.time_scale)
            stack.callback(agents[nid].stop)  # runs before its bus is shut down (LIFO)
        log = None
        if log_path is not None:
            mode = "lockstep" if realtime is None else "realtime"
            info = run_info(scenario, interface, channel, mode, kind, realtime)
            if security is not None:
                info["security"] = security.record()
            if wire is not None:
                info.update(wire.info)
            log = RunLog(log_path, scenario, info)
            stack.callback(log.close)
        if realtime is not None:
            switch = sys.getswitchinterval()
            sys.setswitchinterval(REALTIME_SWITCH_S)  # threads wait for the GIL 0.5 ms, not 5
            stack.callback(sys.setswitchinterval, switch)
        for agent in agents.values():
            agent.start()
        bar = progress_bar(progress, scenario)
        engine = TickEngine(
            scenario, sim_bus, log=log, channel=channel, inject=inject, security=security
        )
        clock: LockstepClock | RealtimeClock
        if realtime is None:
            clock = LockstepClock(reply_timeout_s, progress=bar)
        else:
            time.sleep(settle_s)  # the threads are receiving before the first Sync
            rt_clock = clock = RealtimeClock(realtime, progress=bar)
            if wire is not None:
                rt_clock.on_tick = lambda k: wire.on_tick(k, engine, rt_clock)
        result = clock.run(engine)
        result.log_path = log_path
        for nid, agent in agents.items():
            agent.stop()  # joined before its counters are read
            result.node_drops[nid] = agent.node.drops.copy()
            if security is not None:
                result.node_drops[nid].update(security.drops(nid))
            result.node_lost[nid] = layers[nid].rx_lost
            result.node_faults[nid] = layers[nid].faults
        result.node_max_xi = run_max_xi(a.node for a in agents.values())  # own state, no frame
        if log is not None and taps:
            write_node_state(log, scenario, {n: {"state": t.state()} for n, t in taps.items()})
        # real time: the clock's report, made by run()
        report = clock.report if isinstance(clock, RealtimeClock) else None
        if report is not None:
            for nid, agent in agents.items():
                assert isinstance(agent, RealtimeAgent)  # real time: every agent is one
                report.nodes[nid].timer = agent.stats.as_dict()
            report.log_overload(log, result.end_h(scenario))
        failed = {nid: a.error for nid, a in agents.items() if a.error is not None}
        if failed:
            nid, exc = next(iter(failed.items()))
            raise RunError(f"node {nid} failed: {type(exc).__name__}: {exc}") from exc
        return RunResult(
            result=result,
            lost=clock.lost_nodes,
            interface=interface,
            channel=channel,
            realtime=report,
        )


def run_in_loop(
    scenario,
    log_path: str | None = None,
    interface: str = "virtual",
    channel: str | None = None,
    kind: str | None = None,
    progress=False,
    bus_kwargs: dict[str, Any] | None = None,
    reply_timeout_s: float = 5.0,
    inject=None,
) -> BusRunResult:
    """Lockstep, every node in this process: the engine's counts (:func:`run_inprocess`)."""
    return run_inprocess(
        scenario,
        log_path,
        interface=interface,
        channel=channel,
        estimator=kind,
        progress=progress,
        bus_kwargs=bus_kwargs,
        reply_timeout_s=reply_timeout_s,
        inject=inject,
    ).result


def run_realtime_inprocess(
    scenario,
    log_path: str,
    options: RealtimeOptions,
    *,
    interface: str = "virtual",
    channel: str | None = None,
    estimator: str | None = None,
    progress=False,
    bus_kwargs: dict | None = None,
    settle_s: float = 0.2,
) -> RunResult:
    """Real time, every node a thread of this process (:func:`run_inprocess`)."""
    return run_inprocess(
        scenario,
        log_path,
        realtime=options,
        interface=interface,
        channel=channel,
        estimator=estimator,
        progress=progress,
        bus_kwargs=bus_kwargs,
        settle_s=settle_s,
    )
