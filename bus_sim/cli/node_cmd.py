"""``bess-hil node --node-id N SCENARIO``: one BESS management node as its own process.

The node takes only its own part of the scenario (its id, its neighbours, its gains and
limits), announces itself as a CiA 301 node (:mod:`dbc.nmt`): one boot-up heartbeat, then
its pre-operational heartbeat every :data:`PRE_OP_HEARTBEAT_S` until the simulator starts it
(NMT "start"; a reset before that, e.g. the simulator's reset communication at its start,
boots it again: one boot-up, then the heartbeats), and answers every Sync until the
simulator's end of the run (``RunEnd``, :data:`dbc.layout.RUN_END`), SIGINT or SIGTERM, then
closes its bus and exits 0 (``--stay``: on ``RunEnd`` it waits for the next run instead,
booting again). It obeys the simulator's NMT commands (a stopped node sends its heartbeat
only; after a reset it announces its boot-up again), stops by itself after ``--sync-timeout``
seconds without Sync or a pause of its process longer than that (it then discards what queued
meanwhile), and with ``--die-with-parent`` ends when the process that started it dies
(:mod:`bus_sim.runners.lifetime`). The scenario's faults at this node (node_loss,
frame_loss, reboot, delay, stuck_estimate, frozen_counter, bad_crc, corrupt, wrong_dlc) apply in
its bus layer (:class:`bus_sim.core.faultbus.NodeFaultLayer`), as in an in-process run. With a
``[security]`` profile the node's SecOC endpoint sits outside that layer with the node's own
key share only (``--key-file``, or simulation keys it derives from the seed;
:meth:`bus_sim.core.secured.SecurityContext.for_node`); a ``compromised`` fault of this node
lies there; ``--dut`` (a stock node run as the device under test of ``bess-hil sim --dut
N``) applies no fault row at all: the simulator applies those at a DUT, so the node is fed and
answers as a third-party DUT is and does. ``--report PATH`` writes, at exit, its estimates per
tick, its drops by reason and
its SecOC counts (bus_sim/runners/node_report.py; ``run --processes`` merges them). What a
node process cannot run (``wire_error`` faults, the plant channel) is refused in one line by
the capability table (:mod:`bus_sim.runners.capabilities`) before the bus is opened.
"""

from __future__ import annotations

import argparse
import faulthandler
import math
import signal
import sys
import threading
from typing import TYPE_CHECKING

from bus_sim.cli.argtypes import CYCLE_MS, TIME_SCALE, bounded_int
from bus_sim.cli.busopts import add_bus_arguments, open_bus_from_args, resolved_bus
from dbc.errors import BessHilError
from dbc.layout import NODE_ID_MAX, NODE_ID_MIN

#: ``--step`` choices (bms_node.node.STEPS, not imported here: the parser is built at start-up)
STEPS = ("scalar", "kernel")

if TYPE_CHECKING:
    from bms_node.agent import NodeAgent
    from bms_node.realtime_agent import RealtimeAgent

#: Seconds without Sync (or of a pause) after which a node stops by itself.
DEFAULT_SYNC_TIMEOUT_S = 10.0
#: Producer heartbeat time of a node waiting for its first "start" (CiA 301), s: its
#: pre-operational heartbeat goes out this often until it is started (the simulator's boot-up
#: wait takes two closer than bus_sim.core.bootup.DUPLICATE_GAP_S for two senders).
PRE_OP_HEARTBEAT_S = 0.5
#: How often the life-cycle loop looks at the node (its start, the end of the run), s.
LOOP_POLL_S = 0.05
#: Once the node is told to end, its shutdown (agent thread joined, bus closed, report written)
#: must be over within this many seconds; past it every thread's stack goes to stderr and the
#: process exits with code 1 (a node process never outlives its end silently).
SHUTDOWN_BOUND_S = 15.0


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
        "--step",
        choices=STEPS,
        default="scalar",
        help="the estimator step: scalar (plain floats, default) or kernel (the batched "
        "kernel as a batch of one); both give the same frames, bit for bit",
    )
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
        "--key-file",
        metavar="PATH",
        help="SecOC keys of a [security] run (docs/secoc.md): the node takes its own share "
        "(default: simulation keys derived from [security] seed)",
    )
    parser.add_argument(
        "--report",
        metavar="PATH",
        help="write the node's report at exit (JSON: its state per tick, drops by reason, "
        "SecOC counts; bus_sim/runners/node_report.py)",
    )
    parser.add_argument(
        "--stay",
        action="store_true",
        help="on the simulator's end of the run (RunEnd) wait for the next run (boot-up, "
        "pre-operational heartbeats) instead of exiting",
    )
    parser.add_argument(
        "--dut",
        action="store_true",
        help="a device under test of bess-hil sim --dut N: apply none of the scenario's fault "
        "rows (the simulator applies those at a DUT; README 'Conformance of a DUT')",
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
    from bus_sim.core.faultbus import FaultBus, FaultLayer, NodeFaultLayer
    from hil_scenarios.loader import check_estimator_override, load_scenario

    scenario = load_scenario(args.scenario)
    if args.dut:  # the simulator owns the fault rows at a device under test
        from bus_sim.runners.dut_faults import without_faults

        scenario = without_faults(scenario)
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

    key_file = getattr(args, "key_file", None)
    # what a node process cannot run: one line
    check("node", resolved_bus(args)[0], scenario, key_file=key_file)
    from bus_sim.cli.argtypes import check_key_file

    check_key_file(scenario, key_file)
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
    config = NodeConfig.from_scenario(scenario, args.node_id, args.estimator)
    config.step = getattr(args, "step", "scalar")
    node = BmsNode(config)
    node.nmt.hold_for_start()  # a process of its own waits for the simulator's "start"
    node.announce = True
    layer = NodeFaultLayer(scenario, args.node_id)  # checks the fault parameters first
    from bus_sim.core.secured import SecurityContext
    from bus_sim.runners.node_report import StateTap, node_report, write_report

    # its own key share only (bus_sim/core/secured.py); read before the bus is opened
    security = SecurityContext.for_node(scenario, args.node_id, key_file)
    outer: FaultLayer = layer
    if security is not None:
        outer = secured = security.node_layer(layer, args.node_id)
        secured.renew_on_run_end = args.stay  # the next run's freshness starts again
    tap = StateTap(outer, node) if args.report or scenario.communication.event else None
    if tap is not None:
        outer = tap
    raw = open_bus_from_args(args)
    remote_wire = hasattr(raw, "answer")  # -i simbus: a controller on the simulator's wire
    if hasattr(raw, "medium") and not remote_wire:  # -i simbus on a medium of its own
        raw.shutdown()
        raise BessHilError(
            f"-i simbus -c {getattr(raw, 'channel', '')}: a node process joins the simulator's simulated bus at "
            "its endpoint; give -c ipc://PATH or tcp://HOST:PORT (bess-hil sim -i simbus -c "
            "the same)"
        )
    if (hasattr(raw, "frames_lost") or remote_wire) and not getattr(args, "can_filters", None):
        # zmq: subscribe to the node's frames (and NMT, id 0), so only they reach this process;
        # simbus: the acceptance filters of an in-process node's controller (its frames) and the
        # end of the run, which reaches it past the wire
        from bus_sim.zmqbus.subscriptions import NMT_ID, exact_filters
        from dbc.layout import RUN_END_ID

        wanted = node.frame_ids | {RUN_END_ID} if remote_wire else node.listen_ids
        raw.set_filters(exact_filters(wanted | {NMT_ID}))
    if remote_wire:
        # lockstep: the host waits for this node's answers to a Sync or an NMT command (the
        # frames a node answers at once; bus_sim/simnet/host.py)
        from bus_sim.zmqbus.subscriptions import NMT_ID

        answers = [] if args.realtime else [node.codec.frame_id("Sync"), NMT_ID]
        raw.answer(answers, name=f"node{args.node_id}", rank=args.node_id)  # type: ignore[attr-defined]
    bus = FaultBus(raw, outer)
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
    import gc

    # what start-up built (modules, scenario, codec tables) lives as long as the process: out
    # of the collector's way, so that its full collections do not walk it again and again
    gc.freeze()
    try:
        node.stay = args.stay
        agent.start()
        life_cycle(node, bus, agent, stop, gone, args.stay)
    finally:
        faulthandler.dump_traceback_later(SHUTDOWN_BOUND_S, exit=True, file=sys.stderr)
        agent.stop()
        close_bus(bus, args.node_id)
        if args.report:  # also after an error: what the node did until then
            write_report(args.report, node_report(node, tap, security))
        faulthandler.cancel_dump_traceback_later()
    if agent.error is not None:
        print(f"bess-hil: node {args.node_id}: {agent.error}", file=sys.stderr)
        return 1
    if node.run_end is not None:
        from dbc.layout import RUN_END_REASONS

        tick, reason = node.run_end
        print(
            f"node {args.node_id}: run ended at tick {tick} "
            f"({RUN_END_REASONS.get(reason, reason)}; {node.run_ends} RunEnd frames)",
            file=sys.stderr,
        )
    drops = sum(node.drops.values()) + (
        sum(security.drops(args.node_id).values()) if security else 0
    )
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
        print(f"node {args.node_id}: {agent.stats.line()}", file=sys.stderr)
        stats = dict(agent.stats.as_dict(), max_xi=node.max_xi, node=args.node_id)
        print(STATS_PREFIX + json.dumps(stats), file=sys.stderr)
    return 0


def life_cycle(node, bus, agent, stop: threading.Event, gone, stay: bool) -> None:
    """The node process's NMT life until it ends (its agent answers the frames meanwhile).

    CiA 301: one boot-up, then, while the node is held for its first "start" (pre-operational,
    also after a reset and after the end of a run it stays for), its pre-operational heartbeat
    every :data:`PRE_OP_HEARTBEAT_S`; once started its heartbeat follows the Syncs (the node's
    own rule). Returns on SIGINT/SIGTERM (``stop``), the agent's end, the parent's death
    (``gone``) or the simulator's end of the run (``RunEnd``) unless ``stay``.
    """
    import time

    from dbc.nmt import NmtState

    pre_op = node.codec.encode("Heartbeat", node.node_id, {"NodeState": NmtState.PRE_OPERATIONAL})
    bus.send(node.boot_frame())  # later boot-ups (after a reset) are the agent's
    beat = time.monotonic() + PRE_OP_HEARTBEAT_S
    ends = node.run_ends
    while not stop.is_set() and agent.running and not gone():
        if node.run_ends != ends:
            ends = node.run_ends
            if not stay:
                # the run is over: the process ends (exit 0); a SIGTERM sent meanwhile (the
                # run's own fallback) must not kill it while Python shuts down
                for sig in (signal.SIGINT, signal.SIGTERM):
                    signal.signal(sig, signal.SIG_IGN)
                return
        now = time.monotonic()
        if now >= beat:
            # held and pre-operational, read once: a "start" taken meanwhile ends the train
            if node.nmt.held and node.nmt.state == NmtState.PRE_OPERATIONAL:
                bus.send(pre_op)
            beat = now + PRE_OP_HEARTBEAT_S  # never two closer (a late loop sends one)
        stop.wait(LOOP_POLL_S)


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
