"""``bess-hil node --node-id N SCENARIO``: one BESS management node as its own process.

The node takes only its own part of the scenario (its id, its neighbours, its gains and
limits), announces itself with a boot-up heartbeat (CANopen NMT, :mod:`dbc.nmt`) until the
simulator starts it (NMT "start"), and answers every Sync until SIGINT or SIGTERM, then closes
its bus and exits 0. It obeys the simulator's NMT commands (a stopped node sends its heartbeat
only; after a reset it announces its boot-up again), stops by itself after ``--sync-timeout``
seconds without Sync or a pause of its process longer than that (it then discards what queued
meanwhile), and with ``--die-with-parent`` ends when the process that started it dies
(:mod:`bus_sim.runners.lifetime`). The scenario's faults at this node (node_loss,
frame_loss, reboot, delay, stuck_estimate, frozen_counter, bad_crc, corrupt, wrong_dlc) apply in
its bus layer (:class:`bus_sim.core.faultbus.NodeFaultLayer`), as in an in-process run. What a
node process cannot run (event-triggered Est, SecOC, attack and ``wire_error`` faults, the
plant channel) is refused in one line by the capability table
(:mod:`bus_sim.runners.capabilities`) before the bus is opened.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
from typing import TYPE_CHECKING

from bus_sim.cli.argtypes import CYCLE_MS, TIME_SCALE, bounded_int
from bus_sim.cli.busopts import add_bus_arguments, open_bus_from_args, resolved_bus
from dbc.errors import BessHilError
from dbc.layout import NODE_ID_MAX, NODE_ID_MIN

if TYPE_CHECKING:
    from bms_node.agent import NodeAgent
    from bms_node.realtime_agent import RealtimeAgent

#: Seconds without Sync (or of a pause) after which a node stops by itself.
DEFAULT_SYNC_TIMEOUT_S = 10.0


def check_sync_timeout(value: float | None) -> float | None:
    """``--sync-timeout``: a positive, finite number of seconds (one line otherwise)."""
    if value is not None and not (math.isfinite(value) and value > 0):
        raise BessHilError(f"--sync-timeout {value:g}: must be a positive number of seconds")
    return value


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "node",
        help="run one BESS management node on a CAN bus (its own process)",
        description="Run one BESS management node until SIGINT/SIGTERM.",
    )
    parser.add_argument("scenario", help="scenario file (TOML)")
    parser.add_argument(
        "--node-id",
        type=bounded_int(NODE_ID_MIN, NODE_ID_MAX),
        required=True,
        help="CANopen node id of this node",
    )
    parser.add_argument("--estimator", choices=("ppc", "linear", "prescribed_time"))
    parser.add_argument(
        "--realtime", action="store_true", help="step on its own timer, not on each Sync"
    )
    parser.add_argument(
        "--time-scale",
        type=TIME_SCALE,
        help="real time: simulated s per wall s (default: period / cycle; alone: the cycle is "
        "period / S, 1 ms .. 1 h)",
    )
    parser.add_argument(
        "--cycle-ms",
        type=CYCLE_MS,
        help="real time: timer cycle, ms (default: the DBC's 100 ms, or period / --time-scale; "
        "with --time-scale it must equal period / S)",
    )
    parser.add_argument(
        "--sync-timeout",
        type=float,
        default=DEFAULT_SYNC_TIMEOUT_S,
        metavar="S",
        help="stop (NMT stopped) after S seconds without Sync or a pause longer than S "
        f"(default {DEFAULT_SYNC_TIMEOUT_S:g})",
    )
    parser.add_argument(
        "--print-config",
        action="store_true",
        help="print everything this node needs as JSON (neighbours, gains, period, resolved "
        "rho0, allocation, communication, key ids; docs/PROTOCOL.md) and exit, without a bus",
    )
    parser.add_argument(
        "--die-with-parent",
        action="store_true",
        help="end when the process that started this one dies (bess-hil run --processes)",
    )
    add_bus_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from bms_node.agent import NodeAgent
    from bms_node.node import BmsNode, NodeConfig
    from bus_sim.core.faultbus import FaultBus, NodeFaultLayer
    from hil_scenarios.loader import check_estimator_override, load_scenario

    scenario = load_scenario(args.scenario)
    check_estimator_override(scenario, args.estimator)
    if args.node_id not in scenario.node_ids:
        raise BessHilError(
            f"--node-id {args.node_id}: not a node of {scenario.source} "
            f"(nodes {', '.join(map(str, scenario.node_ids))})"
        )
    if args.print_config:  # any scenario: a device under test may run what a process cannot
        import json

        from hil_scenarios.node_params import node_params

        params = node_params(scenario, args.node_id, estimator=args.estimator)
        print(json.dumps(params, indent=2, sort_keys=True))
        return 0
    from bus_sim.runners.capabilities import check

    check("node", resolved_bus(args)[0], scenario)  # what a node process cannot run: one line
    sync_timeout = check_sync_timeout(args.sync_timeout)
    if not args.realtime:
        for option, value in (("--time-scale", args.time_scale), ("--cycle-ms", args.cycle_ms)):
            if value is not None:
                raise BessHilError(f"{option} {value:g}: only a --realtime node has a wall clock")
    opts = None
    if args.realtime:  # checked before the bus is opened
        from bus_sim.core.realtime import RealtimeOptions

        opts = RealtimeOptions.make(scenario, args.cycle_ms, args.time_scale)
    parent = None
    if args.die_with_parent:
        from bus_sim.runners.lifetime import ParentWatch

        parent = ParentWatch()
    node = BmsNode(NodeConfig.from_scenario(scenario, args.node_id, args.estimator))
    node.nmt.hold_for_start()  # a process of its own waits for the simulator's "start"
    node.announce = True
    layer = NodeFaultLayer(scenario, args.node_id)  # checks the fault parameters first
    raw = open_bus_from_args(args)
    if hasattr(raw, "frames_lost") and not getattr(args, "can_filters", None):
        # zmq: subscribe to the node's frames (and NMT, id 0), so only they reach this process
        from bus_sim.zmqbus.subscriptions import NMT_ID, exact_filters

        raw.set_filters(exact_filters(node.listen_ids | {NMT_ID}))
    bus = FaultBus(raw, layer)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    agent: NodeAgent | RealtimeAgent
    if opts is not None:
        from bms_node.realtime_agent import RealtimeAgent

        agent = RealtimeAgent(node, bus, opts.cycle_s, opts.time_scale, sync_timeout_s=sync_timeout)
    else:
        agent = NodeAgent(node, bus, sync_timeout_s=sync_timeout)
    gone = parent.parent_gone if parent is not None else (lambda: False)
    try:
        agent.start()
        # announce until the simulator starts the node (it may connect later); a late
        # boot-up is ignored by the simulator. Until its first NMT command (the "start"), not
        # while it is not operational: a node paused right after its start (before this
        # loop looked again) is stopped when it resumes and must not announce a boot-up it
        # never went through (the master would take it for a rejoin, without a reset)
        while not node.nmt.commands and not stop.is_set() and agent.running and not gone():
            bus.send(node.boot_frame())
            stop.wait(0.5)
        while not stop.wait(0.2):
            if not agent.running or gone():
                break
    finally:
        agent.stop()
        close_bus(bus, args.node_id)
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
    from bus_sim.runners.buses import LossCountingBus

    if isinstance(raw, LossCountingBus):
        print(f"node {args.node_id}: zmq bus: {raw.summary()}", file=sys.stderr)
    print(f"node {args.node_id}: nmt {nmt_counts(node, agent.watch)}", file=sys.stderr)
    if layer:
        print(f"node {args.node_id}: faults {fault_counts(layer)}", file=sys.stderr)
    if args.realtime:
        import json

        from bus_sim.core.realtime import STATS_PREFIX

        assert isinstance(agent, RealtimeAgent)  # --realtime: opts, a real-time agent
        stats = dict(agent.stats.as_dict(), max_xi=node.max_xi, node=args.node_id)
        print(STATS_PREFIX + json.dumps(stats), file=sys.stderr)
    return 0


def close_bus(bus, node_id: int) -> None:
    """Shut the bus down; a bus whose server is already gone (the run ended first) is reported
    in one line, not a traceback."""
    import can

    try:
        bus.shutdown()
    except (OSError, can.CanError) as exc:
        print(f"bess-hil: node {node_id}: bus closed with an error: {exc}", file=sys.stderr)


def nmt_counts(node, watch) -> str:
    """The node's NMT life as ``key=value`` pairs: its state, the commands it obeyed, its own
    stops, the frames it discarded after a pause, its neighbours' boot-ups."""
    nmt = node.nmt
    parts = [f"state={nmt.state.name.lower()}"]
    parts += [f"{name}={n}" for name, n in sorted(nmt.commands.items())]
    parts += [f"self_stops={nmt.self_stops}", f"jumps={watch.jumps}",
              f"silences={watch.silences}", f"discarded={watch.discarded}",
              f"answers_dropped={watch.dropped}",
              f"neighbour_boot_ups={node.neighbour_boot_ups}"]  # fmt: skip
    return " ".join(parts)


def fault_counts(layer) -> str:
    """What the node's bus layer did, as ``key=value`` pairs (read back by tests and people)."""
    f = layer.faults
    parts = [f"rx_lost={layer.rx_lost}", f"held={f.held}", f"rebooted={f.rebooted}"]
    parts += [f"blocked_{k}={v}" for k, v in sorted(layer.blocked.items())]
    parts += [f"{kind}/{msg}={n}" for (kind, msg), n in sorted(f.applied.items())]
    return " ".join(parts)
