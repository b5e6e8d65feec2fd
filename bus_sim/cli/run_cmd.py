"""``bess-hil run SCENARIO``: the main job -- every node on the bus, logged to MCAP."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
from pathlib import Path

from bus_sim.cli.argtypes import CYCLE_MS, TIME_SCALE, TIMEOUT_S, check_key_file, port
from bus_sim.cli.busopts import add_bus_arguments, bus_kwargs
from bus_sim.cli.live_opts import add_live_arguments, check_wall_clock_options, live_view
from bus_sim.cli.resultopts import (
    add_result_arguments,
    check_summary_path,
    with_network,
    write_summary_json,
)
from dbc.errors import BessHilError


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "run",
        help="run a scenario with every node on a CAN bus (default: the simulated CAN bus)",
        description="Run a scenario CAN-in-the-loop: the bus simulator (plant and clock) and one "
        "BESS management node per scenario node, each its own python-can Bus, in lockstep. "
        "Every frame goes to an MCAP log; the metrics are computed from the log.",
    )
    parser.add_argument("scenario", help="scenario file (TOML)")
    parser.add_argument("-o", "--output", default=None, help="MCAP log (default: runs/<name>.mcap)")
    parser.add_argument(
        "--estimator", choices=("ppc", "linear", "prescribed_time"), help="override the estimator"
    )
    parser.add_argument("--timeout", type=TIMEOUT_S, default=5.0, help="lockstep reply timeout, s")
    add_result_arguments(parser)
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    add_bus_arguments(
        parser,
        default_interface="simbus (lockstep and --realtime; zmq with --processes)",
        channel_help="channel (default on simbus and virtual: a bus private to the run, "
        "logged as bess0)",
    )
    parser.set_defaults(interface=None)  # picked by the mode, see run()
    parser.add_argument(
        "--key-file",
        metavar="PATH",
        help="SecOC keys of a [security] run (docs/secoc.md; without it: simulation keys; "
        "refused for a scenario without a [security] profile)",
    )
    multi = parser.add_argument_group("separate processes and real time (bus_sim/runners/)")
    multi.add_argument(
        "--processes",
        action="store_true",
        help="one bess-hil node process per node (default bus: zmq, a ZeroMQ proxy of ours on "
        "ipc:// unless -c names a running one; -i remote: python-can-remote on 127.0.0.1)",
    )
    multi.add_argument(
        "--broker",
        action="store_true",
        help="-i zmq -c CHANNEL: start the ZeroMQ proxy on CHANNEL in this process",
    )
    multi.add_argument("--remote-port", type=port(), help="port of the python-can-remote server")
    multi.add_argument(
        "--realtime", action="store_true", help="free-running timers instead of lockstep"
    )
    multi.add_argument(
        "--time-scale",
        type=TIME_SCALE,
        help="real time: simulated s per wall s (default: period / cycle); alone, it sets the "
        "cycle to period / S. One tick per cycle: the simulator's period, period / S, must be "
        "1 ms .. 1 h of wall time, and equal --cycle-ms when both are given. In lockstep with "
        "--live: the run is paced to S (a tick every period / S of wall time, the log unchanged)",
    )
    multi.add_argument(
        "--cycle-ms",
        type=CYCLE_MS,
        help="real time: the nodes' (and the simulator's) wall cycle, 1 .. 3600000 ms "
        "(default: the DBC's 100 ms, or period / --time-scale)",
    )
    multi.add_argument(
        "--sync-timeout",
        type=float,
        metavar="S",
        help="node processes: a node stops (NMT stopped) after S s without Sync or a pause "
        "longer than S (default: 0.8 x the simulator's lost-node time, at least 1 s)",
    )
    parser.add_argument(
        "--per-node",
        action="store_true",
        help="print every node's figures (default beyond 8 nodes: min / median / max)",
    )
    add_live_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from bus_sim.core.realtime import RealtimeOptions
    from bus_sim.progress import Progress
    from bus_sim.runners import run as run_scenario
    from hil_scenarios.loader import check_estimator_override, load_scenario
    from hil_scenarios.variants import cut_duration

    scenario = cut_duration(load_scenario(args.scenario), args.duration_h)
    check_estimator_override(scenario, args.estimator)
    check_key_file(scenario, getattr(args, "key_file", None))
    for warning in scenario.warnings:
        print(f"bess-hil: warning: {scenario.source}: {warning}", file=sys.stderr)
    out = output_path(args.output, scenario.name)
    check_summary_path(args)
    check_outputs_apart(args, out)
    check_wall_clock_options(args)  # --time-scale in lockstep: only a --live run, paced
    processes = getattr(args, "processes", False)
    check_process_options(args, processes)
    from bus_sim.cli.node_cmd import check_sync_timeout

    sync_timeout = check_sync_timeout(getattr(args, "sync_timeout", None))
    realtime = RealtimeOptions.from_args(args, scenario) if args.realtime else None
    interface = args.interface
    if interface is None:  # the simulated bus in this process; zmq across processes
        interface = "zmq" if processes else "simbus"
    live_sync = None  # node processes stop after this long without Sync (a paced --live run)
    if processes:
        from bus_sim.runners.processes import default_sync_timeout

        live_sync = sync_timeout or default_sync_timeout(scenario, args.timeout, realtime)
    with (
        sigterm_as_interrupt(),
        live_view(args, scenario, realtime=realtime, sync_timeout_s=live_sync) as live,
    ):
        run = run_scenario(
            scenario,
            str(out),
            processes=processes,
            realtime=realtime,
            interface=interface,
            channel=args.channel,
            estimator=args.estimator,
            reply_timeout_s=args.timeout,
            progress=live.progress(
                None if args.quiet else Progress(scenario.timing.duration_h, scenario.name)
            ),
            remote_port=args.remote_port,
            start_broker=getattr(args, "broker", False),
            bus_kwargs=bus_kwargs(args),
            notify=lambda line: print(line, file=sys.stderr),
            key_file=getattr(args, "key_file", None),
            sync_timeout_s=sync_timeout,
        )
    return print_summary(run, scenario, out, args)


def check_outputs_apart(args: argparse.Namespace, out: Path) -> None:
    """The run log and ``--summary-json`` are neither the scenario file (under any name) nor
    each other: one line before the run, instead of an input or the log overwritten."""
    from bus_sim.outpath import check_not_input, partial_path

    what = "-o" if args.output is not None else "the default log"
    check_not_input(str(out), [args.scenario], what, "the scenario")
    summary = getattr(args, "summary_json", None)
    if summary:
        check_not_input(summary, [args.scenario], "--summary-json", "the scenario")
        check_not_input(summary, [str(out)], "--summary-json", "the run log")
        check_not_input(
            summary, [partial_path(str(out))], "--summary-json", "the run log's partial"
        )


def check_process_options(args: argparse.Namespace, processes: bool) -> None:
    """Options of the node-process mode that another mode would ignore: one line."""
    interface = args.interface
    # --processes runs on zmq by default, and instead of python-can's virtual bus
    zmq = interface == "zmq" or (processes and interface in (None, "virtual"))
    if getattr(args, "broker", False) and not zmq:
        raise BessHilError(
            f"--broker starts a ZeroMQ proxy: it needs -i zmq (the default with --processes), "
            f"not {interface or 'the default simbus'}"
        )
    port = getattr(args, "remote_port", None)
    if port is not None and not (processes and interface == "remote" and not args.channel):
        raise BessHilError(
            f"--remote-port {port}: only bess-hil run --processes -i remote (without -c) starts "
            "a python-can-remote server"
        )
    sync = getattr(args, "sync_timeout", None)
    if sync is not None and not processes:
        raise BessHilError(
            f"--sync-timeout {sync:g}: only node processes (--processes) stop on Sync silence"
        )


def output_path(option: str | None, name: str) -> Path:
    """The run log's path: ``-o`` (checked, never created) or ``runs/<name>.mcap``."""
    from bus_sim.outpath import check_output_path, partial_path

    if option is None:
        out = Path("runs") / f"{name}.mcap"  # the loader keeps the name a plain file name
        if not out.parent.is_dir():
            check_output_path(str(out.parent), "default log folder")
            out.parent.mkdir()
    else:
        out = Path(option)
    if out.suffix != ".mcap":
        raise BessHilError(f"-o {out}: the run log is written as .mcap")
    what = "-o" if option is not None else ""
    check_output_path(str(out), what)
    partial = partial_path(str(out))
    if os.path.isdir(partial):
        raise BessHilError(f"{what} {out}: its partial file {partial} is a directory".lstrip())
    return out


@contextlib.contextmanager
def sigterm_as_interrupt():
    """SIGTERM ends every run like Ctrl-C (in-process, node processes, real time): the clock's
    KeyboardInterrupt path finishes the log (footer and summary), the children are stopped and
    the run exits 130. The previous handler is restored after the run; only the main thread
    can install one (a run called from another thread keeps the default)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def terminate(*_):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def print_summary(run, scenario, out: Path, args: argparse.Namespace) -> int:
    """Print the run's summary (metrics and verdict from the log, read once:
    :func:`bus_sim.analysis.outcome.evaluate_log`); returns the documented exit code."""
    from bus_sim.analysis.outcome import evaluate_log
    from bus_sim.cli.summary import (
        drops_line,
        guard_lines,
        load_line,
        outcome_lines,
        realtime_lines,
        wire_lines,
    )
    from bus_sim.runners.processes import exit_description

    per_node = getattr(args, "per_node", False)
    result = run.result
    outcome = evaluate_log(str(out), run)
    sim_s = max(result.ticks - 1, 0) * scenario.timing.period_s
    speed = (
        f"{result.ticks} ticks ({sim_s / 3600:g} h simulated) in {result.wall_s:.2f} s wall, "
        f"{result.frames / max(result.wall_s, 1e-9):,.0f} frames/s"
    ) + ("  [interrupted]" if result.interrupted else "")
    if run.processes or run.realtime is not None:
        mode = "real time" if run.realtime is not None else "lockstep"
        where = f"{run.interface} {run.channel}" + (
            (" (broker started by us)" if run.interface == "zmq" else " (server started by us)")
            if run.server_url
            else ""
        )
        what = "processes" if run.processes else "threads"
        print(f"{scenario.name}: {scenario.n} node {what}, {mode}, on {where}: {speed}")
    else:
        print(f"{scenario.name}: {scenario.n} nodes, {speed}")
    for line in outcome_lines(outcome, per_node):
        print(line)
    print(load_line(scenario))
    for stats in run.bus:
        print(wire_lines(stats, scenario))
    counts = outcome.logged.frame_counts if outcome.logged is not None else result.frame_counts
    print(f"frames: {', '.join(f'{k} {v}' for k, v in sorted(counts.items()))}; "
          f"total {sum(counts.values())}")  # fmt: skip
    dropped = drops_line(result.node_drops, per_node)
    if dropped:
        print(dropped)
    from bus_sim.cli.security_summary import security_lines

    for line in security_lines(result.security):
        print(line)
    for line in guard_lines(result):
        print(line)
    if result.timeouts and run.bus:
        print(
            f"late set-points: {result.timeouts} (node, tick) Cmd frames not in their tick's "
            "slot (the converter held its last set-point)"
        )
    elif result.timeouts:
        print(f"lockstep timeouts: {result.timeouts} (node, tick) replies missed")
    for node in run.nodes:
        if node.node_id in run.early_exits:
            print(
                f"node {node.node_id}: process exited early with "
                f"{exit_description(run.early_exits[node.node_id])} at tick {node.exited_at_tick}"
            )
        elif node.proc.returncode not in (0, None):
            print(
                f"node {node.node_id}: process ended with {exit_description(node.proc.returncode)}"
            )
    if run.realtime is not None and outcome.trace is not None:
        run.realtime.set_max_xi_from_trace(outcome.trace)
        print(realtime_lines(run.realtime, per_node))
    print(f"log: {out}")
    code = outcome.exit_code(args.check)
    write_summary_json(args, with_network(outcome.as_json(args.check), result))
    return code
