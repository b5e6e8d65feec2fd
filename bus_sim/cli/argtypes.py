"""argparse ``type=`` helpers shared by every subcommand: numbers that are finite and in range.

Each helper returns a callable that argparse calls with the option's text; a bad value raises
:class:`argparse.ArgumentTypeError`, which the parser turns into one line on stderr
(``bess-hil: error: argument --timeout: inf is not a finite number``) and exit code 2.
``float("nan")`` and ``float("inf")`` parse, so a plain ``type=float`` lets them through: a
NaN compares false with every bound and once made a real-time run wait for ever.
Also here: :func:`check_key_file`, the one check of ``--key-file`` against the scenario.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

from dbc.errors import BessHilError

#: TCP/UDP ports a server may listen on (0 would ask the OS for any port).
PORT_MIN, PORT_MAX = 1, 65535


def _bounds(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    left = "(" if lo_open else "["
    right = ")" if hi_open else "]"
    a = "-inf" if lo is None else f"{lo:g}"
    b = "inf" if hi is None else f"{hi:g}"
    return f"{left}{a}, {b}{right}"


def finite_float(
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
) -> Callable[[str], float]:
    """A float that is finite and within ``lo`` .. ``hi`` (``None``: unbounded on that side;
    ``lo_open``/``hi_open``: the bound itself excluded)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid float value: {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text} is not a finite number")
        below = lo is not None and (value <= lo if lo_open else value < lo)
        above = hi is not None and (value >= hi if hi_open else value > hi)
        if below or above:
            raise argparse.ArgumentTypeError(
                f"{text} is outside {_bounds(lo, hi, lo_open, hi_open)}"
            )
        return value

    parse.__name__ = "float"  # argparse names the type in its own messages
    return parse


def positive_float(hi: float | None = None) -> Callable[[str], float]:
    """A finite float above 0 (and at most ``hi``)."""
    return finite_float(0.0, hi, lo_open=True)


def bounded_int(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """An integer within ``lo`` .. ``hi`` (inclusive)."""

    def parse(text: str) -> int:
        try:
            value = int(text, 0)
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid int value: {text!r}") from None
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"{text} is outside {_bounds(lo, hi, False, False)}")
        return value

    parse.__name__ = "int"
    return parse


def port() -> Callable[[str], int]:
    """A TCP port number, 1 .. 65535."""
    return bounded_int(PORT_MIN, PORT_MAX)


#: The options several commands share.
#: A wait, s: above 0, at most a day (``threading`` refuses waits beyond about 49 days).
TIMEOUT_S = positive_float(86_400.0)
#: Simulated seconds per wall second of a real-time run.
TIME_SCALE = positive_float(1e6)
#: A real-time wall cycle, ms: 1 ms (a timer finer than that only spins) .. an hour, the
#: bounds of the simulator's period in wall time (bus_sim/core/realtime.py).
CYCLE_MS = finite_float(1.0, 3_600_000.0)
#: A time in a log, s from its first frame.
LOG_TIME_S = finite_float(0.0)


def check_key_file(scenario, key_file: str | None) -> None:
    """``--key-file PATH`` (``run``, ``sim``, ``node``) needs a scenario with a ``[security]``
    profile: without one no frame is authenticated and the keys would be ignored (a missing
    file too): one line."""
    if key_file is not None and not scenario.security.on:
        raise BessHilError(f"--key-file {key_file}: the scenario has no [security] profile")
