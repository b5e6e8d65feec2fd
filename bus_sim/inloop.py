"""CAN in the loop, in one process: every node its own python-can Bus and thread.

``run_in_loop`` opens one bus per node and one for the simulator on the same channel of any
python-can interface (default: the in-process ``virtual`` interface on a channel private to
the run, logged as ``bess0``: :func:`bus_sim.channels.run_channels`), starts a :class:`bms_node.agent.NodeAgent` per node, runs the
:class:`bus_sim.busmaster.LockstepMaster` with an MCAP :class:`bus_sim.runlog.RunLog`, and
always stops every thread and closes every bus and the log, also on an error or Ctrl-C.
"""

from __future__ import annotations

from contextlib import ExitStack
from typing import Any

import can

from bms_node.agent import NodeAgent
from bms_node.errors import BusError, RunError
from bms_node.node import BmsNode, NodeConfig
from bus_sim.busmaster import BusRunResult, LockstepMaster
from bus_sim.channels import run_channels
from bus_sim.faults import NodeFaults, RxLoss
from bus_sim.progress import Progress
from bus_sim.runlog import RunLog


def open_bus(interface: str, channel: str, **kwargs: Any) -> can.BusABC:
    """``can.Bus`` with python-can's errors turned into one-line :class:`BusError`."""
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanError, ValueError, OSError, ImportError, TypeError) as exc:
        raise BusError(f"cannot open {interface} bus on channel {channel!r}: {exc}") from exc


def run_in_loop(
    scenario,
    log_path: str | None = None,
    interface: str = "virtual",
    channel: str | None = None,
    kind: str | None = None,
    progress: bool = False,
    bus_kwargs: dict[str, Any] | None = None,
    reply_timeout_s: float = 5.0,
    inject=None,
) -> BusRunResult:
    """Run ``scenario`` through the bus; see the module docstring."""
    bus_kwargs = dict(bus_kwargs or {})
    channel, transport = run_channels(interface, channel)  # logged name, bus channel
    kind = kind or scenario.estimator.kind
    with ExitStack() as stack:
        sim_bus = open_bus(interface, transport, **bus_kwargs)
        stack.callback(sim_bus.shutdown)
        agents: dict[int, NodeAgent] = {}
        node_faults: dict[int, NodeFaults] = {}
        for nid in scenario.node_ids:
            bus = open_bus(interface, transport, **bus_kwargs)
            stack.callback(bus.shutdown)
            rx_loss = RxLoss(scenario, nid)
            faults = NodeFaults(scenario, nid)
            agent = NodeAgent(
                BmsNode(NodeConfig.from_scenario(scenario, nid, kind)),
                bus,
                rx_filter=rx_loss if rx_loss else None,
                rx_hook=faults.rx if faults else None,
                tx_hook=faults.tx if faults else None,
            )
            node_faults[nid] = faults
            agents[nid] = agent
            stack.callback(agent.stop)  # runs before its bus is shut down (LIFO)
        log = None
        if log_path is not None:
            log = RunLog(
                log_path,
                scenario,
                {
                    "interface": interface,
                    "channel": channel,
                    "mode": "lockstep",
                    "estimator": kind,
                    "period_s": scenario.timing.period_s,
                },
            )
            stack.callback(log.close)
        for agent in agents.values():
            agent.start()
        master = LockstepMaster(
            scenario,
            sim_bus,
            log=log,
            channel=channel,
            reply_timeout_s=reply_timeout_s,
            on_node_loss=lambda nid: agents[nid].stop(),
            progress=Progress(scenario.timing.duration_h, scenario.name) if progress else None,
            inject=inject,
        )
        result = master.run()
        result.log_path = log_path
        for nid, agent in agents.items():
            agent.stop()  # joined before its counters are read
            result.node_drops[nid] = agent.node.drops.copy()
            result.node_lost[nid] = agent.rx_lost
            result.node_faults[nid] = node_faults[nid]
        failed = {nid: a.error for nid, a in agents.items() if a.error is not None}
        if failed:
            nid, exc = next(iter(failed.items()))
            raise RunError(f"node {nid} failed: {type(exc).__name__}: {exc}") from exc
        return result
