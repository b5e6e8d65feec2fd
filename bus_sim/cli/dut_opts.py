"""``bess-hil sim`` options for devices under test: ``--dut N [--dut M ...]``,
``--tolerance X``, ``--bounds-only``, ``--junit FILE`` (bus_sim/conformance/).

:func:`add_dut_arguments` adds them; :func:`conformance_from_args` checks them against the
scenario before the run (one line, exit code 2; the fault rows at a DUT the simulator cannot
apply are the capability table's lines, bus_sim/runners/dut_faults.py, those it applies in part
one warning line each) and makes the run's watcher;
:func:`report_duts` prints each DUT's verdict table after the run summary and writes the
JUnit file; :func:`dut_exit_code` makes ``--check`` exit 1 when a DUT failed.
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from bus_sim.cli.argtypes import positive_float
from dbc.errors import BessHilError

if TYPE_CHECKING:
    from bus_sim.conformance import Conformance


def add_dut_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("devices under test (README: 'Conformance of a DUT')")
    group.add_argument(
        "--dut",
        type=int,
        action="append",
        metavar="N",
        help="judge node N (a node of the scenario, running elsewhere) against the reference "
        "node run in shadow, tick by tick; repeat for several DUTs, each judged on its own",
    )
    group.add_argument(
        "--tolerance",
        type=positive_float(),
        metavar="X",
        help="largest |DUT - reference| of Est and Cmd values that passes (default 1e-05: one "
        "step of the DBC's grid)",
    )
    group.add_argument(
        "--bounds-only",
        action="store_true",
        help="the DUTs run another algorithm: judge their estimates on the paper's bounds "
        "(funnel, consensus errors), not against the reference",
    )
    group.add_argument(
        "--junit",
        metavar="FILE",
        help="write the DUT verdicts as JUnit XML, one test case per check (atomically)",
    )


def conformance_from_args(args: argparse.Namespace, scenario, log_path: str) -> Conformance | None:
    """The run's watcher (None without ``--dut``); a bad combination is one line."""
    duts = list(dict.fromkeys(args.dut or []))
    if not duts:
        for option, given in (
            ("--tolerance", args.tolerance is not None),
            ("--bounds-only", args.bounds_only),
            ("--junit", args.junit),
        ):
            if given:
                raise BessHilError(f"{option}: only with --dut N (a device under test)")
        return None
    ids = list(scenario.node_ids)
    for nid in duts:
        if nid not in ids:
            raise BessHilError(
                f"--dut {nid}: not a node of {scenario.name} (nodes {', '.join(map(str, ids))})"
            )
    if args.junit:
        from bus_sim.outpath import check_output_path, same_file

        check_output_path(args.junit, "--junit")
        if same_file(args.junit, log_path):
            raise BessHilError(f"--junit {args.junit}: is the run log (-o); choose another file")
    from bus_sim.conformance import DEFAULT_TOLERANCE, Conformance

    tolerance = DEFAULT_TOLERANCE if args.tolerance is None else args.tolerance
    from bus_sim.cli.busopts import resolved_bus
    from bus_sim.runners import capabilities
    from bus_sim.runners.dut_faults import dut_warnings

    # the rows at a DUT the simulator cannot apply: the table's line, before any warning
    mode = "sim_realtime" if getattr(args, "realtime", False) else "sim"
    capabilities.check(
        mode, resolved_bus(args)[0], scenario, key_file=getattr(args, "key_file", None), duts=duts
    )
    conf = Conformance(scenario, duts, tolerance=tolerance, bounds_only=args.bounds_only)

    for line in dut_warnings(scenario, duts):  # rows the simulator applies in part
        print(f"bess-hil: warning: {line}", file=sys.stderr)
    return conf


def report_duts(args: argparse.Namespace, conf: Conformance | None, scenario) -> None:
    """Print every DUT's verdict table; write ``--junit``."""
    if conf is None:
        return
    if not conf.verdicts:
        print("DUT verdicts: none (the run did not get to judge them)")
    for nid, counts in conf.fault_counts().items():
        shown = ", ".join(f"{k} {v}" for k, v in counts.items())
        print(f"faults the simulator applied at DUT {nid}: {shown}")
    for verdict in conf.verdicts:
        print(verdict.table())
    if args.junit and conf.verdicts:
        from bus_sim.conformance.junit import write_junit

        write_junit(args.junit, conf.verdicts, scenario.name)
        print(f"junit: {args.junit}")


def dut_exit_code(code: int, check: bool, conf: Conformance | None) -> int:
    """``code`` (the run's), or 1 (``--check``) when it is 0 and a DUT failed."""
    from bus_sim.analysis.outcome import EXIT_OK, EXIT_OUTSIDE

    if code == EXIT_OK and check and conf is not None and not all(v.ok for v in conf.verdicts):
        return EXIT_OUTSIDE
    return code


def dut_json(document: dict, conf: Conformance | None, code: int) -> dict:
    """``--summary-json``'s document with the DUT verdicts (``dut``) and the exit code."""
    if conf is None:
        return document
    faults = {str(n): c for n, c in conf.fault_counts().items()}
    return {**document, "dut": [v.as_json() for v in conf.verdicts], "dut_faults": faults,
            "exit_code": code}  # fmt: skip
