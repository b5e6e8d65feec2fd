"""python-can's own bus options (``can.cli``) for every bess-hil command that opens a bus.

``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``, ``--fd``, ``--data-bitrate``,
``--timing KEY=VALUE ...``, ``--filter ID:MASK|ID~MASK ...`` (hex, as ``can.logger``),
``--bus-kwargs KEY=VALUE ...``: :func:`can.cli.add_bus_arguments` adds them, so they take the
same values as python-can's tools. Options left out come from python-can's configuration file
and environment (``can.util.load_config``), as for python-can's own tools, unless the command
gives a default (``run`` and ``replay``: the ``virtual`` interface).

Three things differ from ``can.cli`` so that bad input stays one line on stderr, exit 2: a bad
``--filter`` value is an argparse error (python-can lets its ``ValueError`` through), the
parsed ``--filter``/``--timing`` values are not echoed on stdout, and ``-i`` accepts any name,
so that an unknown interface gets python-can's own message when the bus is opened.
"""

from __future__ import annotations

import argparse
import contextlib
import io
from typing import Any

import can
import can.cli

from bus_sim.runners.buses import config_cli_args
from dbc.errors import BusError

#: The options that give a bus config back (for the ``bess-hil node`` processes of a run).
bus_cli_args = config_cli_args

#: Namespace attributes ``can.cli`` fills (its ``dest`` names), in its order.
BUS_KEYS = ("channel", "interface", "bitrate", "fd", "data_bitrate", "can_filters", "timing")


class _OneLineAction(argparse.Action):
    """Mixed into python-can's argparse actions: a bad value is an argparse error, no echo."""

    def __call__(self, parser, namespace, values, option_string=None):
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                super().__call__(parser, namespace, values, option_string)
        except ValueError as exc:
            shown = " ".join(values) if isinstance(values, list) else values
            raise argparse.ArgumentError(self, f"{shown!r}: {exc}") from None


def add_bus_arguments(
    parser: argparse.ArgumentParser,
    *,
    default_interface: str | None = None,
    channel_help: str | None = None,
) -> None:
    """python-can's bus options on ``parser``; ``default_interface`` when ``-i`` is left out,
    ``channel_help`` says what no ``-c`` means."""
    before = len(parser._actions)
    can.cli.add_bus_arguments(
        parser, filter_arg=True, group_title="CAN bus (python-can's options, as can.logger)"
    )
    for action in parser._actions[before:]:
        if action.dest == "interface":
            action.choices = None  # python-can names an unknown interface when opening the bus
            if default_interface is not None:
                action.help = f"python-can interface (default: {default_interface})"
        elif action.dest == "channel" and channel_help:
            action.help = channel_help
        elif action.dest == "can_filters":
            action.metavar = "ID:MASK"
            action.help = (
                "receive filters, hex: ID:MASK passes id & MASK == ID & MASK, ID~MASK the others"
            )
        if type(action).__module__ == "can.cli":
            cls = type(action)
            action.__class__ = type(cls.__name__, (_OneLineAction, cls), {})
    if default_interface is not None:
        parser.set_defaults(interface=default_interface, channel=None)


def bus_config(args: argparse.Namespace) -> dict[str, Any]:
    """The keyword arguments of ``can.Bus`` the options give (as ``can.cli`` builds them)."""
    config: dict[str, Any] = {}
    for key in BUS_KEYS:
        value = getattr(args, key, None)
        if value is not None and value is not False:
            config[key] = value
    config.update(getattr(args, "bus_kwargs", None) or {})
    return config


def bus_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """:func:`bus_config` without interface and channel (for runners that take those apart)."""
    config = bus_config(args)
    config.pop("interface", None)
    config.pop("channel", None)
    return config


def resolved_bus(args: argparse.Namespace) -> tuple[str | None, str | None]:
    """``(interface, channel)`` of the bus the options open: the options, else python-can's
    configuration file and environment (as ``can.Bus`` resolves them); what cannot be
    resolved (an unknown interface, no interface anywhere) stays as the options give it, for
    the bus opening to report."""
    import can.util

    config = bus_config(args)
    resolved: dict[str, Any]
    try:
        resolved = dict(can.util.load_config(config=config))
    except Exception:  # noqa: BLE001 -- reported in one line when the bus is opened
        resolved = config
    channel = resolved.get("channel")
    return resolved.get("interface"), None if channel is None else str(channel)


def open_bus(config: dict[str, Any]) -> can.BusABC:
    """``can.Bus(**config)`` with python-can's errors as one-line :class:`BusError`."""
    try:
        return can.Bus(**config)
    except (can.CanError, ValueError, OSError, ImportError, TypeError) as exc:
        raise bus_error(config, exc) from exc


def open_bus_from_args(args: argparse.Namespace) -> can.BusABC:
    """The bus the options name, through :func:`can.cli.create_bus_from_namespace`."""
    try:
        return can.cli.create_bus_from_namespace(args)
    except argparse.ArgumentError as exc:  # python-can wraps the cause: report the cause
        cause = exc.__cause__ or exc
        raise bus_error(bus_config(args), cause) from cause


def bus_error(config: dict[str, Any], exc: BaseException) -> BusError:
    """One line: which bus could not be opened, and python-can's reason."""
    if isinstance(exc, can.exceptions.CanInterfaceNotImplementedError):
        return BusError(
            f"interface {config.get('interface')!r} is not available: {_one_line(exc)}"
            f" (known: {', '.join(sorted(can.VALID_INTERFACES))})"
        )
    where = ", ".join(f"{k}={v!r}" for k, v in config.items()) or "python-can configuration"
    return BusError(f"cannot open CAN bus ({where}): {_one_line(exc)}")


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__
