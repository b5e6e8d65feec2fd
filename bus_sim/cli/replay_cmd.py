"""``bess-hil replay LOG``: play recorded CAN frames onto a python-can bus, timing scaled.

Reads our MCAP and every format python-can reads (BLF, ASC, candump .log, TRC, CSV, ...).
Frames are sent at their recorded times divided by ``--speed`` (deadline-based, so no drift
builds up), or as fast as possible with ``--max``. ``--start``/``--stop`` are seconds from the
first frame of the log; ``--id-filter`` keeps frames whose id matches ``ID`` or ``ID:MASK``;
``--map LOG=BUS`` sends the frames of log channel LOG to bus channel BUS (each BUS opened on
the interface; unmapped log channels are skipped). Error frames are skipped unless
``--error-frames``. Progress goes to stderr about once a second on long runs.
"""

from __future__ import annotations

import argparse
import sys

import can

from bus_sim.cli.busopts import add_bus_arguments, bus_config, open_bus
from bus_sim.cli.live_opts import add_live_arguments, replay_view
from bus_sim.cli.logopts import add_selection_arguments
from bus_sim.tools import replay as rp


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "replay",
        help="play a CAN log onto a bus with the recorded timing (x --speed)",
        description=__doc__.split("\n\n")[1] if __doc__ else None,
    )
    p.add_argument("log", metavar="LOG", help="log file (.mcap, .blf, .asc, .log, .trc, .csv, ...)")
    add_bus_arguments(
        p, default_interface="virtual", channel_help="bus channel (default: the interface's)"
    )
    timing = p.add_mutually_exclusive_group()
    timing.add_argument(
        "--speed",
        default="1",
        metavar="F",
        help=f"time scale: F x the recorded speed ({rp.MIN_SPEED:g} .. {rp.MAX_SPEED:g}; default 1)",
    )
    timing.add_argument("--max", action="store_true", help="send as fast as possible")
    p.add_argument(
        "--loop", default="1", metavar="N", help="play N times, or 'forever' (default 1)"
    )
    add_selection_arguments(p)
    p.add_argument(
        "--map",
        action="append",
        default=[],
        metavar="LOG=BUS",
        help="send frames of log channel LOG on bus channel BUS (repeatable)",
    )
    p.add_argument("--error-frames", action="store_true", help="also send error frames")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress or summary on stderr")
    add_live_arguments(p, "the log (every topic of a run log; its playback range)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from bus_sim.mcaplog.frames import quiet_truncation

    speed = None if args.max else rp.parse_speed(args.speed)
    loops = rp.parse_loops(args.loop)
    filters = rp.parse_id_filters(args.id_filter)
    mapping = rp.parse_channel_map(args.map)
    if args.start is not None and args.start < 0:
        raise rp.ReplayOptionError(f"--start: {args.start:g} is negative")
    if args.start is not None and args.stop is not None and args.stop < args.start:
        raise rp.ReplayOptionError(f"--stop {args.stop:g} is before --start {args.start:g}")
    reader = rp.open_log(args.log)  # fail early, before opening any bus
    reader.stop()
    speed_text = "max speed" if speed is None else f"x{speed:g}"

    def progress(result: rp.ReplayResult) -> None:
        if not args.quiet:
            rp.print_progress(result, speed_text)

    config = bus_config(args)
    buses = []
    try:
        target: can.BusABC | dict[str, can.BusABC]
        if mapping:
            target = {}
            for log_channel, bus_channel in mapping.items():
                bus = open_bus({**config, "channel": bus_channel})
                buses.append(bus)
                target[log_channel] = bus
        else:
            bus = open_bus(config)
            buses.append(bus)
            target = bus
        with quiet_truncation(), replay_view(args, speed) as feed:
            # --live: the feed reads and paces the log (bus_sim/live/replay_feed.py)
            result = rp.replay(
                target,
                args.log if feed is None else feed.frames,
                speed=speed if speed is not None else 1.0,
                max_speed=speed is None or feed is not None,
                loops=loops,
                id_filters=filters,
                start=args.start,
                stop=args.stop,
                error_frames=args.error_frames,
                progress=progress,
                progress_interval=1.0,
            )
            if feed is not None and feed.truncated:
                result.truncated, result.problem = True, feed.problem
    finally:
        for bus in buses:
            bus.shutdown()
    if result.truncated and result.frames_sent + result.frames_skipped == 0:
        raise rp.no_frames_error(args.log, result.problem)
    if not args.quiet:
        loops_text = f", {result.loops_done} loops" if result.loops_done > 1 else ""
        print(
            f"replay: {result.frames_sent} frames sent ({result.frames_skipped} skipped{loops_text}),"
            f" log time {result.log_time_reached:.3f} s in {result.wall_seconds:.3f} s"
            f" ({speed_text})",
            file=sys.stderr,
        )
    if result.truncated:
        print(
            f"bess-hil: warning: {args.log} is truncated ({result.problem}):"
            f" replayed up to log time {result.log_time_reached:.3f} s",
            file=sys.stderr,
        )
    return 0
