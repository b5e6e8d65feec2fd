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
    add_bus_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from bms_node.codec import get_codec
    from bus_sim.cli.summary import metrics_table
    from bus_sim.core.bootup import wait_for_boot_ups
    from bus_sim.core.engine import TickEngine
    from bus_sim.core.lockstep import LockstepClock
    from bus_sim.log_trace import load_run
    from bus_sim.metrics import compute
    from bus_sim.progress import Progress
    from bus_sim.runlog import RunLog
    from hil_scenarios.loader import load_scenario

    scenario = load_scenario(args.scenario)
    out = output_path(args.output, scenario.name)
    config = bus_config(args)
    channel = str(config.get("channel", "can0"))
    from bus_sim.runners.echoing import refuse_echoing

    refuse_echoing(config.get("interface"), "bess-hil sim")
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
    logged = load_run(str(out))
    print(
        f"{scenario.name}: {result.ticks} ticks in {result.wall_s:.2f} s wall, {result.frames} frames"
    )
    print(metrics_table(compute(logged.trace, logged.scenario), logged.trace))
    if result.timeouts:
        print(f"lockstep timeouts: {result.timeouts}", file=sys.stderr)
    if hasattr(bus, "frames_lost"):  # zmq: the sequence gaps this bus saw
        print(f"zmq bus: {bus.summary()}", file=sys.stderr)
    print(f"log: {out}")
    return 130 if result.interrupted else 0
