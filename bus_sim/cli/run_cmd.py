"""``bess-hil run SCENARIO``: the main job -- every node on the bus, logged to MCAP."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bms_node.errors import BessHilError
from bus_sim.cli.busopts import add_bus_arguments, bus_kwargs


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "run",
        help="run a scenario with every node on a CAN bus (default: python-can virtual bus)",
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
        default_interface="virtual",
        channel_help="channel (default on virtual: a bus private to the run, logged as bess0)",
    )
    multi = parser.add_argument_group("separate processes and real time (bus_sim/processes.py)")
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
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from bus_sim.inloop import run_in_loop
    from bus_sim.log_trace import load_run
    from bus_sim.metrics import compute, format_table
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
    if getattr(args, "processes", False) or getattr(args, "realtime", False):
        from bus_sim.processes import run_cli

        return run_cli(args, scenario, out)
    result = run_in_loop(
        scenario,
        str(out),
        interface=args.interface,
        channel=args.channel,
        kind=args.estimator,
        progress=not args.quiet,
        reply_timeout_s=args.timeout,
        bus_kwargs=bus_kwargs(args),
    )
    logged = load_run(str(out))
    metrics = compute(logged.trace, logged.scenario)
    sim_s = max(result.ticks - 1, 0) * scenario.timing.period_s
    print(
        f"{scenario.name}: {scenario.n} nodes, {result.ticks} ticks ({sim_s / 3600:g} h simulated) "
        f"in {result.wall_s:.2f} s wall, {result.frames / max(result.wall_s, 1e-9):,.0f} frames/s"
        + ("  [interrupted]" if result.interrupted else "")
    )
    print("metrics from the log:")
    print(format_table([metrics]))
    print(_load_line(logged, scenario))
    counts = ", ".join(f"{k} {v}" for k, v in sorted(logged.frame_counts.items()))
    print(f"frames: {counts}; total {sum(logged.frame_counts.values())}")
    if result.drops:
        print("dropped by the simulator: " + ", ".join(f"{k} {v}" for k, v in result.drops.items()))
    if result.timeouts:
        print(f"lockstep timeouts: {result.timeouts} (node, tick) replies missed")
    print(f"log: {out}")
    if result.interrupted:
        return 130
    if args.check and not all(metrics.within_bounds.values()):
        return 1
    return 0


def _load_line(logged, scenario) -> str:
    """Bus load of the run's traffic at the scenario's bitrate, at the DBC's 100 ms tick."""
    from bus_sim.busload import scenario_load

    bitrate = scenario.timing.bitrate
    report = scenario_load(scenario, bitrates=(bitrate,))
    load = report.loads[bitrate]
    warn = "  WARNING: above 70 %" if load > 0.7 else ""
    return (
        f"bus load at {bitrate // 1000} kbit/s (100 ms tick, worst-case stuffing): "
        f"{load * 100:.1f} % ({report.frames_per_s:.0f} frames/s){warn}"
    )
