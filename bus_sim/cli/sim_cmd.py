"""``bess-hil sim SCENARIO``: the bus simulator (plant and clock) as its own process, lockstep.

Waits for the boot-up heartbeats of every node (``--startup-timeout``; the boot-ups are not
logged, so the log equals an in-process run's), then drives the tick engine with the lockstep
clock and the MCAP log (the simulator-side faults in its bus layer) and prints the metrics
computed from the log. SIGINT/SIGTERM end the run with a finished log.
"""

from __future__ import annotations

import argparse
import signal
import sys

from bus_sim.cli.argtypes import TIMEOUT_S
from bus_sim.cli.busopts import add_bus_arguments, bus_config, open_bus_from_args
from bus_sim.cli.resultopts import add_result_arguments, check_summary_path, write_summary_json
from bus_sim.cli.run_cmd import output_path


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "sim",
        help="run the bus simulator (plant, clock, MCAP log) against node processes",
        description="Run the bus simulator in lockstep against nodes started with bess-hil node.",
    )
    parser.add_argument("scenario", help="scenario file (TOML)")
    parser.add_argument("-o", "--output", default=None, help="MCAP log (default: runs/<name>.mcap)")
    parser.add_argument("--startup-timeout", type=TIMEOUT_S, default=30.0, help="wait for nodes, s")
    parser.add_argument("--timeout", type=TIMEOUT_S, default=5.0, help="lockstep reply timeout, s")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    add_result_arguments(parser)
    parser.add_argument(
        "--per-node",
        action="store_true",
        help="print every node's figures (default beyond 8 nodes: min / median / max)",
    )
    add_bus_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from bus_sim.analysis.outcome import evaluate_log
    from bus_sim.cli.summary import guard_lines, load_line, outcome_lines
    from bus_sim.core.bootup import wait_for_boot_ups
    from bus_sim.core.engine import TickEngine
    from bus_sim.core.lockstep import LockstepClock
    from bus_sim.logs.runlog import RunLog
    from bus_sim.progress import Progress
    from bus_sim.runners.result import RunResult
    from dbc.codec import get_codec
    from hil_scenarios.loader import load_scenario
    from hil_scenarios.variants import cut_duration

    scenario = cut_duration(load_scenario(args.scenario), args.duration_h)
    out = output_path(args.output, scenario.name)
    check_summary_path(args)
    config = bus_config(args)
    channel = str(config.get("channel", "can0"))
    from bus_sim.runners.echoing import refuse_echoing

    refuse_echoing(config.get("interface"), "bess-hil sim")
    from bus_sim.runners import refuse_secured

    refuse_secured(scenario, None, "the simulator against node processes (bess-hil sim)")
    bus = open_bus_from_args(args)

    def interrupt(*_):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)
    try:
        codec = get_codec()
        wait_for_boot_ups(bus, scenario.node_ids, args.startup_timeout)
        with RunLog(
            str(out),
            scenario,
            {
                "interface": config.get("interface", ""),
                "channel": channel,
                "mode": "lockstep, processes",
                "estimator": scenario.estimator.kind,
                "period_s": scenario.timing.period_s,
            },
        ) as log:
            engine = TickEngine(scenario, bus, log=log, codec=codec, channel="can0")
            clock = LockstepClock(
                args.timeout,
                progress=None
                if args.quiet
                else Progress(scenario.timing.duration_h, scenario.name),
            )
            result = clock.run(engine)
    finally:
        bus.shutdown()
    outcome = evaluate_log(str(out), RunResult(result=result, processes=True))
    print(
        f"{scenario.name}: {result.ticks} ticks in {result.wall_s:.2f} s wall, {result.frames} frames"
    )
    for line in outcome_lines(outcome, args.per_node):
        print(line)
    print(load_line(scenario))
    counts = outcome.logged.frame_counts if outcome.logged is not None else result.frame_counts
    print(f"frames: {', '.join(f'{k} {v}' for k, v in sorted(counts.items()))}; "
          f"total {sum(counts.values())}")  # fmt: skip
    for line in guard_lines(result):
        print(line)
    if result.timeouts:
        print(
            f"late set-points: {result.timeouts} (node, tick) Cmd frames not in their tick's "
            "reply window (lockstep timeouts; the converter held its last set-point)"
        )
    if hasattr(bus, "frames_lost"):  # zmq: the sequence gaps this bus saw
        print(f"zmq bus: {bus.summary()}", file=sys.stderr)
    print(f"log: {out}")
    code = outcome.exit_code(args.check)
    write_summary_json(args, outcome.as_json(args.check))
    return code
