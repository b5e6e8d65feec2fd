"""``bess-hil broker CHANNEL``: the ZeroMQ proxy of the ``zmq`` interface, on its own.

Binds the two endpoints ``CHANNEL`` names (:mod:`bus_sim.zmqbus.endpoints`: ``ipc://PATH``,
``tcp://HOST:PORT`` and PORT+1, ``PUB,SUB`` or a name) and forwards every frame until SIGINT
or SIGTERM; ``--stats S`` prints the proxy's message counters every S seconds on stderr.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from dbc.errors import BessHilError, BusError


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "broker",
        help="run the ZeroMQ proxy the zmq interface's buses meet at",
        description="Run ZeroMQ's XPUB/XSUB proxy for `-i zmq -c CHANNEL` buses until "
        "SIGINT/SIGTERM. tcp://HOST:PORT binds PORT (publishers) and PORT+1 (subscribers); "
        "ipc://PATH binds PATH.pub and PATH.sub.",
    )
    parser.add_argument(
        "channel", metavar="CHANNEL", help="ipc://PATH, tcp://HOST:PORT (e.g. tcp://*:5555), "
        "PUB_ENDPOINT,SUB_ENDPOINT or a name"
    )  # fmt: skip
    parser.add_argument("--hwm", type=int, default=None, help="high-water mark, frames")
    parser.add_argument(
        "--stats", type=float, metavar="S", help="print the proxy's counters every S seconds"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from bus_sim.zmqbus import DEFAULT_HWM, Broker, BrokerError, ChannelError

    if args.hwm is not None and args.hwm < 0:
        raise BessHilError(f"--hwm {args.hwm}: must be 0 (no limit) or positive")
    if args.stats is not None and args.stats <= 0:
        raise BessHilError(f"--stats {args.stats:g}: must be positive")
    try:
        broker = Broker(args.channel, DEFAULT_HWM if args.hwm is None else args.hwm)
    except ChannelError as exc:
        raise BessHilError(str(exc)) from exc
    except BrokerError as exc:
        raise BusError(str(exc)) from exc
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    ep = broker.endpoints
    print(f"bess-hil broker: publish at {ep.pub}, subscribe at {ep.sub}", file=sys.stderr)
    try:
        while not stop.wait(args.stats or 0.5):
            if args.stats:
                s = broker.statistics()
                print(
                    f"bess-hil broker: {s['frontend_msgs_in']} messages in, "
                    f"{s['backend_msgs_out']} out",
                    file=sys.stderr,
                    flush=True,
                )
    finally:
        broker.close()
    return 0
