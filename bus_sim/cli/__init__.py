"""The ``bess-hil`` command line.

One module per subcommand (``bus_sim/cli/<name>_cmd.py``), each exposing
``add_subparser(subparsers)`` which registers the subcommand and sets ``func`` to a callable
taking the parsed namespace and returning an exit code.

Errors: any :class:`dbc.errors.BessHilError` becomes one line on stderr
(``bess-hil: error: ...``) and its exit code (2 for bad input); ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from typing import NoReturn

from dbc.errors import BessHilError

#: Subcommand modules in the order ``--help`` lists them.
SUBCOMMANDS: tuple[str, ...] = (
    "simulate",
    "run",
    "dbc",
    "node",
    "sim",
    "broker",
    "replay",
    "monitor",
    "rerun",
    "report",
    "export",
    "sweep",
)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: the problem and where to look, no usage block."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="bess-hil",
        description="CAN bus emulator for distributed BESS management nodes.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    parser.add_argument("--version", action="version", version=_version())
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        importlib.import_module(f"bus_sim.cli.{name}_cmd").add_subparser(subparsers)
    return parser


def _version() -> str:
    from bus_sim import __version__

    return f"bess-hil {__version__}"


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except BessHilError as exc:
        if args.debug:
            raise
        print(f"bess-hil: error: {exc}{_kept(exc)}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt as exc:
        print(f"bess-hil: interrupted{_kept(exc)}", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away (``bess-hil dbc | head``): stop quietly, as can-utils do
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141


def _kept(exc: BaseException) -> str:
    """The tail of the error line naming the partial log a failed run left (bus_sim/logs/runlog.py)."""
    kept = getattr(exc, "partial_log", None)
    return f" (what was logged is kept in {kept})" if kept else ""


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
