"""``bess-hil run SCENARIO``: the main job -- every node on the bus, logged to MCAP."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from bms_node.errors import BessHilError, LogFileError
from bus_sim.cli.busopts import add_bus_arguments, bus_kwargs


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
    parser.add_argument("--timeout", type=float, default=5.0, help="lockstep reply timeout, s")
    parser.add_argument(
        "--check", action="store_true", help="exit 1 if a metric is outside its bound"
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    add_bus_arguments(
        parser,
        default_interface="simbus (lockstep; virtual with --realtime, remote with --processes)",
        channel_help="channel (default on simbus and virtual: a bus private to the run, "
        "logged as bess0)",
    )
    parser.set_defaults(interface=None)  # picked by the mode, see run()
    multi = parser.add_argument_group("separate processes and real time (bus_sim/runners/)")
    multi.add_argument(
        "--processes",
        action="store_true",
        help="one bess-hil node process per node (default bus: python-can-remote on 127.0.0.1, "
        "started by us unless -c gives a server URL)",
    )
    multi.add_argument("--remote-port", type=int, help="port of the python-can-remote server")
    multi.add_argument(
        "--realtime", action="store_true", help="free-running timers instead of lockstep"
    )
    multi.add_argument(
        "--time-scale", type=float, help="real time: simulated s per wall s (default: period/cycle)"
    )
    multi.add_argument(
        "--cycle-ms", type=float, help="real time: wall cycle, ms (default: the DBC's 100 ms)"
    )
    parser.add_argument(
        "--per-node",
        action="store_true",
        help="print every node's figures (default beyond 8 nodes: min / median / max)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from bus_sim.core.realtime import RealtimeOptions
    from bus_sim.progress import Progress
    from bus_sim.runners import run as run_scenario
    from hil_scenarios.loader import load_scenario

    scenario = load_scenario(args.scenario)
    for warning in scenario.warnings:
        print(f"bess-hil: warning: {scenario.source}: {warning}", file=sys.stderr)
    out = Path(args.output) if args.output else Path("runs") / f"{scenario.name}.mcap"
    if out.suffix != ".mcap":
        raise BessHilError(f"-o {out}: the run log is written as .mcap")
    out.parent.mkdir(parents=True, exist_ok=True)
    if args.timeout <= 0:
        raise BessHilError(f"--timeout {args.timeout}: must be positive")
    processes = getattr(args, "processes", False)
    realtime = RealtimeOptions.from_args(args, scenario) if args.realtime else None
    interface = args.interface
    if interface is None:  # the simulated bus in lockstep; python-can's virtual bus otherwise
        interface = "virtual" if processes or realtime is not None else "simbus"
    if (
        processes or realtime is not None
    ) and threading.current_thread() is threading.main_thread():

        def terminate(*_):
            raise KeyboardInterrupt  # SIGTERM ends the run like Ctrl-C: log finished, children stopped

        signal.signal(signal.SIGTERM, terminate)
    run = run_scenario(
        scenario,
        str(out),
        processes=processes,
        realtime=realtime,
        interface=interface,
        channel=args.channel,
        estimator=args.estimator,
        reply_timeout_s=args.timeout,
        progress=None if args.quiet else Progress(scenario.timing.duration_h, scenario.name),
        remote_port=args.remote_port,
        bus_kwargs=bus_kwargs(args),
        notify=lambda line: print(line, file=sys.stderr),
    )
    return print_summary(run, scenario, out, args)


def print_summary(run, scenario, out: Path, args: argparse.Namespace) -> int:
    """Print the run's summary (metrics from the log); returns the exit code."""
    from bus_sim.cli.summary import (
        drops_line,
        guard_lines,
        load_line,
        metrics_table,
        realtime_lines,
        wire_lines,
    )
    from bus_sim.core.liveness import logged_losses, with_detected_losses
    from bus_sim.log_trace import load_run
    from bus_sim.metrics import compute
    from bus_sim.runners.processes import exit_description

    per_node = getattr(args, "per_node", False)
    result = run.result
    losses = logged_losses(str(out))
    if run.realtime is not None:
        from bus_sim.realtime_metrics import realtime_metrics

        logged, metrics = realtime_metrics(str(out))
    else:
        try:
            logged = load_run(str(out))
        except LogFileError as exc:
            if not run.bus:
                raise
            # an overloaded simulated bus may carry no Cmd at all: the bus figures say why
            print(f"{scenario.name}: {scenario.n} nodes on simbus: no metrics: {exc}")
            for report in run.bus:
                print(wire_lines(report, scenario))
            print(f"log: {out}")
            return 1
        metrics = compute(logged.trace, with_detected_losses(logged.scenario, losses))
    sim_s = max(result.ticks - 1, 0) * scenario.timing.period_s
    speed = (
        f"{result.ticks} ticks ({sim_s / 3600:g} h simulated) in {result.wall_s:.2f} s wall, "
        f"{result.frames / max(result.wall_s, 1e-9):,.0f} frames/s"
    ) + ("  [interrupted]" if result.interrupted else "")
    if run.processes or run.realtime is not None:
        mode = "real time" if run.realtime is not None else "lockstep"
        where = f"{run.interface} {run.channel}" + (
            " (server started by us)" if run.server_url else ""
        )
        what = "processes" if run.processes else "threads"
        print(f"{scenario.name}: {scenario.n} node {what}, {mode}, on {where}: {speed}")
    else:
        print(f"{scenario.name}: {scenario.n} nodes, {speed}")
    print("metrics from the log" + (" (over the remaining nodes)" if losses else "") + ":")
    print(metrics_table(metrics, logged.trace, per_node))
    print(load_line(scenario))
    for stats in run.bus:
        print(wire_lines(stats, scenario))
    counts = ", ".join(f"{k} {v}" for k, v in sorted(logged.frame_counts.items()))
    print(f"frames: {counts}; total {sum(logged.frame_counts.values())}")
    if result.drops:
        print("dropped by the simulator: " + ", ".join(f"{k} {v}" for k, v in result.drops.items()))
    dropped = drops_line(result.node_drops, per_node)
    if dropped:
        print(dropped)
    for line in guard_lines(result):
        print(line)
    if result.timeouts and run.bus:
        print(
            f"late set-points: {result.timeouts} (node, tick) Cmd frames not in their tick's "
            "slot (the converter held its last set-point)"
        )
    elif result.timeouts:
        print(f"lockstep timeouts: {result.timeouts} (node, tick) replies missed")
    for rec in losses:
        print(
            f"node {rec['node']} lost at t = {rec['t_h']:.4f} h (no frame for "
            f"{rec['detail'].get('silence_ticks')} periods; last heard at tick "
            f"{rec['detail'].get('last_heard_tick')})"
        )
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
    if run.realtime is not None:
        run.realtime.set_max_xi_from_trace(logged.trace)
        print(realtime_lines(run.realtime, per_node))
    print(f"log: {out}")
    if result.interrupted:
        return 130
    if args.check and not all(metrics.within_bounds.values()):
        return 1
    return 0
