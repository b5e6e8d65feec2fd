"""``bess-hil monitor [bus options] [--dbc FILE] [--key-file F] [LOG]``: watch a bus, decoded.

A terminal view (``textual``) of a bus another process can reach (``-i zmq -c CHANNEL``,
socketcan, ``remote``; python-can's configuration when no ``-i``), or of a log file (any
format python-can reads, bess-hil's MCAP included): one row per message and node with its
frames, rate, last values, alive counter, E2E state (and with ``--key-file``, the SecOC MAC
state), drops by reason; above it the bus load, the drops of the bus by reason and every
node's NMT state. Keys: ``/`` filter, ``p`` pause, ``s`` sort, ``q`` quit. When the output is
not a terminal, the table is printed as text: a log's once, at its end; a bus's every
``--window`` seconds until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from bus_sim.cli.argtypes import positive_float
from bus_sim.cli.busopts import add_bus_arguments, bus_config, open_bus_from_args, resolved_bus
from dbc.errors import BessHilError

#: python-can interfaces whose buses no other process can reach.
PRIVATE = ("virtual", "simbus")


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "monitor",
        help="a terminal view of a bus or a log, decoded: rates, values, E2E, drops, NMT",
        description=(__doc__ or "").split("\n\n")[1].replace("``", ""),
    )
    p.add_argument("log", nargs="?", metavar="LOG", help="a log file to view instead of a bus")
    add_bus_arguments(
        p, channel_help="bus channel (-i zmq: the proxy's, e.g. ipc:///tmp/bess or tcp://...)"
    )
    p.add_argument("--dbc", metavar="FILE", help="decode with this DBC (default: bess-hil's)")
    p.add_argument(
        "--key-file",
        metavar="PATH",
        help="SecOC keys of a [security] run (docs/secoc.md): the MAC of every secured frame "
        "is checked (the nodes are those the file has a link key for)",
    )
    p.add_argument(
        "--secoc-profile",
        choices=("classic", "fd"),
        default=None,
        help="the run's [security] profile (with --key-file; default classic)",
    )
    p.add_argument(
        "--window",
        type=positive_float(3600.0),
        default=5.0,
        metavar="S",
        help="rates and bus load over the last S s of a bus (a log: over its whole span)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from bus_sim.live.monitor_model import DEFAULT_BITRATE, DEFAULT_DATA_BITRATE, MonitorModel
    from bus_sim.live.monitor_source import open_source

    secoc = _secoc(args)
    codec = _codec(args.dbc)
    config = bus_config(args)
    model = MonitorModel(
        codec,
        secoc=secoc,
        bitrate=int(config.get("bitrate") or DEFAULT_BITRATE),
        data_bitrate=int(config.get("data_bitrate") or DEFAULT_DATA_BITRATE),
        window_s=None if args.log else args.window,
    )
    if args.log is not None:
        if getattr(args, "interface", None) is not None or getattr(args, "channel", None):
            raise BessHilError(f"{args.log}: a log or a bus (-i, -c), not both")
        from bus_sim.tools import replay as rp

        rp.open_log(args.log).stop()  # one line for a missing or unknown file, now
        source = open_source(model, log=args.log)
        where = args.log
    else:
        interface, channel = resolved_bus(args)
        if interface in PRIVATE:
            raise BessHilError(
                f"-i {interface}: its buses are private to the process that opens them; "
                "monitor a bus another process can reach (-i zmq -c CHANNEL, socketcan, remote)"
            )
        bus = open_bus_from_args(args)
        where = f"{interface} {channel}" if channel else str(interface)
        source = open_source(model, bus=bus, what=where)
    if sys.stdout.isatty():
        from bus_sim.optional import require

        require("textual", "textual", "bess-hil monitor's terminal view")
        from bus_sim.live.monitor_app import run_app

        source.start()
        try:
            run_app(source, where)
        finally:
            source.stop()
        if source.error:
            raise BessHilError(f"monitor: {source.error}")
        return 0
    return _print(source, where, args.window, args.log is not None)


def _print(source, where: str, every_s: float, log: bool) -> int:
    """Not a terminal: the table as text (a log: at its end; a bus: every ``every_s``)."""
    from bus_sim.live.monitor_model import format_screen
    from bus_sim.live.monitor_source import source_status

    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    source.start()
    try:
        while not stop.wait(0.1 if log else every_s):
            if log and not source.done:
                continue
            with source.lock:
                print(format_screen(source.model, source.now(), source_status(source)), flush=True)
            if log:
                break
            print(flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        source.stop()
    if source.error:
        raise BessHilError(f"monitor: {source.error}")
    return 0


def _codec(path: str | None):
    if path is None:
        return None
    from dbc.codec import Codec

    return Codec(path)


def _secoc(args: argparse.Namespace):
    if args.key_file is None:
        if args.secoc_profile is not None:
            raise BessHilError("--secoc-profile: only with --key-file")
        return None
    if args.log is not None:
        raise BessHilError(
            f"--key-file: {args.log}: a log holds the frames as their receivers authenticated "
            "them (plain layout): there is no MAC to check"
        )
    from bus_sim.live.monitor_model import SecocWatch
    from dbc.secoc.keys import load_key_file

    return SecocWatch(args.secoc_profile or "classic", load_key_file(args.key_file))
