"""``bess-hil node --node-id N SCENARIO``: one BESS management node as its own process.

The node takes only its own part of the scenario (its id, its neighbours, its gains and
limits), announces itself with a boot-up heartbeat, and answers every Sync until SIGINT or
SIGTERM, then closes its bus and exits 0. The scenario's faults at this node (node_loss,
frame_loss, reboot, delay, stuck_estimate, frozen_counter, bad_crc, corrupt, wrong_dlc) apply in
its bus layer (:class:`bus_sim.core.faultbus.NodeFaultLayer`), as in an in-process run.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from bms_node.errors import BessHilError
from bus_sim.cli.busopts import add_bus_arguments, open_bus_from_args


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "node",
        help="run one BESS management node on a CAN bus (its own process)",
        description="Run one BESS management node until SIGINT/SIGTERM.",
    )
    parser.add_argument("scenario", help="scenario file (TOML)")
    parser.add_argument("--node-id", type=int, required=True, help="CANopen node id of this node")
    parser.add_argument("--estimator", choices=("ppc", "linear", "prescribed_time"))
    parser.add_argument(
        "--realtime", action="store_true", help="step on its own timer, not on each Sync"
    )
    parser.add_argument("--time-scale", type=float, help="real time: simulated s per wall s")
    parser.add_argument("--cycle-ms", type=float, help="real time: timer cycle (default: DBC)")
    add_bus_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from bms_node.agent import NodeAgent
    from bms_node.node import BmsNode, NodeConfig
    from bus_sim.core.faultbus import FaultBus, NodeFaultLayer
    from hil_scenarios.loader import load_scenario

    scenario = load_scenario(args.scenario)
    if scenario.communication.event:
        raise BessHilError(f"{scenario.source}: event-triggered Est runs on the simulated bus in lockstep only (bess-hil run -i simbus), not in a node process")  # fmt: skip
    if args.node_id not in scenario.node_ids:
        raise BessHilError(
            f"--node-id {args.node_id}: not a node of {scenario.source} "
            f"(nodes {', '.join(map(str, scenario.node_ids))})"
        )
    node = BmsNode(NodeConfig.from_scenario(scenario, args.node_id, args.estimator))
    layer = NodeFaultLayer(scenario, args.node_id)  # checks the fault parameters first
    bus = FaultBus(open_bus_from_args(args), layer)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if args.realtime:
        from bms_node.realtime_agent import RealtimeAgent
        from bus_sim.core.realtime import RealtimeOptions

        try:
            opts = RealtimeOptions.make(scenario, args.cycle_ms, args.time_scale)
        except BessHilError:
            bus.shutdown()
            raise
        agent = RealtimeAgent(node, bus, opts.cycle_s, opts.time_scale)
    else:
        agent = NodeAgent(node, bus)
    try:
        agent.start()
        # announce until the plant's first Meas frame arrives (the simulator may connect later);
        # a late boot-up is ignored by the simulator
        while node.soc is None and not stop.is_set() and agent.running:
            bus.send(node.boot_frame())
            stop.wait(0.5)
        while not stop.wait(0.2):
            if not agent.running:
                break
    finally:
        agent.stop()
        bus.shutdown()
    if agent.error is not None:
        print(f"bess-hil: node {args.node_id}: {agent.error}", file=sys.stderr)
        return 1
    drops = sum(node.drops.values())
    print(
        f"node {args.node_id}: {agent.received} frames received, {agent.sent} sent, "
        f"{drops} dropped, {len(node.violations)} funnel violations, "
        f"{node.neighbour_drops} neighbour drops, {node.neighbour_rejoins} rejoins",
        file=sys.stderr,
    )
    if layer:
        print(f"node {args.node_id}: faults {fault_counts(layer)}", file=sys.stderr)
    if args.realtime:
        import json

        from bus_sim.core.realtime import STATS_PREFIX

        stats = dict(agent.stats.as_dict(), max_xi=node.max_xi, node=args.node_id)
        print(STATS_PREFIX + json.dumps(stats), file=sys.stderr)
    return 0


def fault_counts(layer) -> str:
    """What the node's bus layer did, as ``key=value`` pairs (read back by tests and people)."""
    f = layer.faults
    parts = [f"rx_lost={layer.rx_lost}", f"held={f.held}", f"rebooted={f.rebooted}"]
    parts += [f"blocked_{k}={v}" for k, v in sorted(layer.blocked.items())]
    parts += [f"{kind}/{msg}={n}" for (kind, msg), n in sorted(f.applied.items())]
    return " ".join(parts)
