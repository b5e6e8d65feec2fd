"""Options that select frames of a log, shared by ``bess-hil replay`` and ``bess-hil export``."""

from __future__ import annotations

import argparse

from bus_sim.cli.argtypes import LOG_TIME_S


def add_selection_arguments(p: argparse.ArgumentParser) -> None:
    """``--id-filter ID[:MASK]`` (repeatable), ``--start S``, ``--stop S`` (seconds of log time)."""
    p.add_argument(
        "--id-filter",
        action="append",
        default=[],
        metavar="ID[:MASK]",
        help="only frames with arbitration_id & MASK == ID & MASK (repeat or comma-separate)",
    )
    p.add_argument(
        "--start", type=LOG_TIME_S, default=None, metavar="S", help="from S s of log time"
    )
    p.add_argument(
        "--stop", type=LOG_TIME_S, default=None, metavar="S", help="up to S s of log time"
    )
