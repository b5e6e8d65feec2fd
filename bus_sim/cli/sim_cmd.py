"""``bess-hil sim SCENARIO``: the bus simulator (plant and clock) as its own process.

The run is :func:`bus_sim.runners.run_sim` (the capability table's refusals, then
:func:`bus_sim.runners.processes.run_external`): it resets every node's communication and waits
for the boot-up or pre-operational heartbeat of every node (``--startup-timeout``; none is
logged, so the log equals an in-process run's), starts them, then drives the tick engine with
the lockstep clock (``--realtime``: its own wall-clock timer, ``--cycle-ms``) and the MCAP log
(the simulator-side faults in its bus layer), on the interface and channel the bus options and
python-can's configuration give, which the log's ``run`` metadata records. A node silent for
``silence_ticks`` is declared lost, stopped, reset when heard and started again on its boot-up;
answers to stale Syncs are dropped and counted; at the end the nodes are sent ``RunEnd`` (they
exit). This command prints the metrics computed from the log. SIGINT/SIGTERM end the run with
a finished log. ``--dut N`` (bus_sim/cli/dut_opts.py, bus_sim/conformance/): each device
under test is judged against the reference node run in shadow, its verdict table printed
after the summary (``--check``: exit 1 when one fails).
"""

from __future__ import annotations

import argparse
import sys

from bus_sim.cli.argtypes import CYCLE_MS, TIME_SCALE, TIMEOUT_S
from bus_sim.cli.busopts import add_bus_arguments, open_bus_from_args, resolved_bus
from bus_sim.cli.dut_opts import add_dut_arguments, conformance_from_args
from bus_sim.cli.live_opts import add_live_arguments, check_wall_clock_options, live_view
from bus_sim.cli.resultopts import (
    add_result_arguments,
    check_summary_path,
    with_network,
    write_summary_json,
)
from bus_sim.cli.run_cmd import output_path, sigterm_as_interrupt


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "sim",
        help="run the bus simulator (plant, clock, MCAP log) against node processes",
        description="Run the bus simulator (lockstep, or --realtime) against nodes started with "
        "bess-hil node.",
    )
    parser.add_argument("scenario", help="scenario file (TOML)")
    parser.add_argument("-o", "--output", default=None, help="MCAP log (default: runs/<name>.mcap)")
    parser.add_argument("--startup-timeout", type=TIMEOUT_S, default=30.0, help="wait for nodes, s")
    parser.add_argument("--timeout", type=TIMEOUT_S, default=5.0, help="lockstep reply timeout, s")
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="the simulator on its own wall-clock timer (the nodes: bess-hil node --realtime "
        "with the same cycle), not lockstep",
    )
    parser.add_argument(
        "--time-scale",
        type=TIME_SCALE,
        help="real time: simulated s per wall s (default: period / cycle; alone: the cycle is "
        "period / S, 1 ms .. 1 h); in lockstep with --live: the run paced to S (log unchanged)",
    )
    parser.add_argument(
        "--cycle-ms",
        type=CYCLE_MS,
        help="real time: the simulator's period in wall ms (default: the DBC's 100 ms, or "
        "period / --time-scale); give the nodes the same",
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    add_result_arguments(parser)
    parser.add_argument(
        "--per-node",
        action="store_true",
        help="print every node's figures (default beyond 8 nodes: min / median / max)",
    )
    parser.add_argument(
        "--key-file",
        metavar="PATH",
        help="SecOC keys of a [security] run (docs/secoc.md): the simulator's (default: "
        "simulation keys from [security] seed)",
    )
    add_dut_arguments(parser)
    add_bus_arguments(parser)
    add_live_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from bus_sim.analysis.outcome import evaluate_log
    from bus_sim.cli.summary import guard_lines, load_line, outcome_lines, wire_lines
    from bus_sim.progress import Progress
    from bus_sim.runners import run_sim
    from hil_scenarios.loader import load_scenario
    from hil_scenarios.variants import cut_duration

    scenario = cut_duration(load_scenario(args.scenario), args.duration_h)
    out = output_path(args.output, scenario.name)
    check_summary_path(args)
    interface, channel = resolved_bus(args)
    from bus_sim.cli.argtypes import check_key_file

    check_key_file(scenario, args.key_file)
    dut = conformance_from_args(args, scenario, str(out))  # --dut: devices under test
    realtime = None
    if args.realtime:
        from bus_sim.core.realtime import RealtimeOptions

        realtime = RealtimeOptions.from_args(args, scenario)
    check_wall_clock_options(args)  # --time-scale in lockstep: only a --live run, paced
    with (
        sigterm_as_interrupt(),
        live_view(args, scenario, realtime=realtime, nodes_elsewhere=True) as live,
    ):
        run = run_sim(
            scenario,
            str(out),
            interface=interface,
            channel=channel,
            bus_factory=lambda: open_bus_from_args(args),
            reply_timeout_s=args.timeout,
            startup_timeout_s=args.startup_timeout,
            key_file=args.key_file,
            progress=live.progress(
                None if args.quiet else Progress(scenario.timing.duration_h, scenario.name)
            ),
            realtime=realtime,
            dut=dut,
        )
    result = run.result
    outcome = evaluate_log(str(out), run)
    print(
        f"{scenario.name}: {result.ticks} ticks in {result.wall_s:.2f} s wall, {result.frames} frames"
    )
    for line in outcome_lines(outcome, args.per_node):
        print(line)
    print(load_line(scenario))
    for stats in run.bus:  # -i simbus: the wire hosted here (load per second on the wall clock)
        print(wire_lines(stats, scenario))
    counts = outcome.logged.frame_counts if outcome.logged is not None else result.frame_counts
    print(f"frames: {', '.join(f'{k} {v}' for k, v in sorted(counts.items()))}; "
          f"total {sum(counts.values())}")  # fmt: skip
    for line in guard_lines(result):
        print(line)
    from bus_sim.cli.security_summary import security_lines

    for line in security_lines(result.security):
        print(line)
    if result.timeouts:
        print(
            f"late set-points: {result.timeouts} (node, tick) Cmd frames not in their tick's "
            "reply window (lockstep timeouts; the converter held its last set-point)"
        )
    from bus_sim.core.realtime import RealtimeReport

    if isinstance(run.realtime, RealtimeReport) and outcome.trace is not None:
        from bus_sim.cli.summary import realtime_lines

        run.realtime.set_max_xi_from_trace(outcome.trace)
        print(realtime_lines(run.realtime, args.per_node))
    for line in run.messages:  # lost nodes; zmq: the sequence gaps the simulator's bus saw
        print(line, file=sys.stderr)
    print(f"log: {out}")
    from bus_sim.cli.dut_opts import dut_exit_code, dut_json, report_duts

    report_duts(args, dut, scenario)  # each DUT's verdict table, --junit
    code = dut_exit_code(outcome.exit_code(args.check), args.check, dut)
    write_summary_json(args, dut_json(with_network(outcome.as_json(args.check), result), dut, code))
    return code
