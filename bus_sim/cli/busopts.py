"""python-can's usual bus options, as ``can.logger`` takes them, for the bess-hil commands.

``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``, ``--fd``, ``--bus-kwargs k=v ...``.
Options left out come from python-can's configuration file and environment
(``can.util.load_config``), as for python-can's own tools.
"""

from __future__ import annotations

import argparse
import ast
from typing import Any

import can

from bms_node.errors import BusError


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("CAN bus (python-can options)")
    group.add_argument(
        "-i", "--interface", help="python-can interface, e.g. virtual, socketcan, remote"
    )
    group.add_argument("-c", "--channel", help="channel, e.g. vcan0 or ws://127.0.0.1:54701/")
    group.add_argument("-b", "--bitrate", type=int, help="bitrate, bit/s")
    group.add_argument("--fd", action="store_true", help="open the bus in CAN FD mode")
    group.add_argument(
        "--bus-kwargs",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="further keyword arguments of can.Bus (values are Python literals or strings)",
    )


def bus_config(args: argparse.Namespace) -> dict[str, Any]:
    config: dict[str, Any] = {}
    for key in ("interface", "channel", "bitrate"):
        if getattr(args, key, None) is not None:
            config[key] = getattr(args, key)
    if getattr(args, "fd", False):
        config["fd"] = True
    for item in getattr(args, "bus_kwargs", []):
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise BusError(f"--bus-kwargs {item!r}: expected KEY=VALUE")
        try:
            config[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            config[key] = value
    return config


def open_bus_from_args(args: argparse.Namespace) -> can.BusABC:
    config = bus_config(args)
    try:
        return can.Bus(**config)
    except (can.CanError, ValueError, OSError, ImportError, TypeError) as exc:
        where = ", ".join(f"{k}={v!r}" for k, v in config.items()) or "python-can configuration"
        raise BusError(f"cannot open CAN bus ({where}): {exc}") from exc
