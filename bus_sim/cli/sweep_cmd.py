"""``bess-hil sweep SPEC -o TABLE``: run a campaign (many points of one scenario) into a table."""

from __future__ import annotations

import argparse
import sys

from bus_sim.cli.argtypes import bounded_int

#: The most local worker processes (a pool beyond the cores only shares them).
MAX_WORKERS = 1024


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "sweep",
        help="run a campaign: a scenario swept over faults and parameters, into one table",
        description="Run every point of a campaign file (hil_scenarios/campaigns/*.toml: a base "
        "scenario, the fields to vary as grids or seeded random samples, the mode and the "
        "metrics) and write one row per point to TABLE (.parquet or .csv): the point's fields, "
        "its seed, the metrics, the verdict, wall time, worker and versions. Points already in "
        "TABLE are not run again, so an interrupted campaign resumes. 'bess-hil report TABLE' "
        "draws its maps.",
    )
    parser.add_argument("spec", metavar="SPEC", help="campaign file (TOML)")
    parser.add_argument("-o", "--output", required=True, metavar="TABLE",
                        help="results table, .parquet (pyarrow) or .csv")  # fmt: skip
    parser.add_argument("--points", type=bounded_int(1), metavar="N",
                        help="run only the first N points")  # fmt: skip
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--workers", type=bounded_int(1, MAX_WORKERS), metavar="N",
                       help="local process pool size (default: all cores; 1: this process)")  # fmt: skip
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="run the points on the Dask distributed cluster whose scheduler "
                       "is at ADDRESS (e.g. tcp://127.0.0.1:8786)")  # fmt: skip
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress line")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from bus_sim.campaign import build_points, load_spec, run_campaign
    from bus_sim.campaign.executors import default_workers
    from bus_sim.campaign.table import check_suffix
    from bus_sim.progress import CountProgress
    from dbc.textfile import shown

    check_suffix(args.output)
    spec = load_spec(args.spec)
    tasks = build_points(spec)
    where = (
        f"Dask scheduler {args.scheduler}"
        if args.scheduler
        else "this process"
        if args.workers == 1
        else f"{args.workers or default_workers()} local processes"
    )
    n = len(tasks) if args.points is None else min(len(tasks), args.points)
    print(f"{spec.name}: {n} of {len(tasks)} points, mode {spec.mode}, on {where}")
    progress = CountProgress(n, spec.name, enabled=not args.quiet)
    try:
        result = run_campaign(spec, args.output, points=args.points, workers=args.workers,
                              scheduler=args.scheduler, progress=progress, tasks=tasks)  # fmt: skip
    except KeyboardInterrupt:
        print(f"bess-hil: interrupted; the points done are in {shown(args.output)} "
              "(run the same command again to resume)", file=sys.stderr)  # fmt: skip
        return 130
    print(
        f"{spec.name}: {result.ran} point(s) run in {result.wall_s:.1f} s wall, "
        f"{result.skipped} already in the table, {result.failed} failed: {result.table}"
    )
    return 1 if result.failed else 0
