"""``bess-hil simulate SCENARIO``: the reference runner (no CAN), metrics table, time series."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from bms_node.errors import BessHilError
from bus_sim.cli.resultopts import add_result_arguments, check_summary_path, write_summary_json


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "simulate",
        help="run a scenario on the reference runner (all nodes at once, no CAN)",
        description="Run a scenario on the reference runner and print the metrics against the "
        "paper's bounds. Time series go to -o as CSV (one row per tick) or .npz.",
    )
    parser.add_argument("scenario", help="scenario file (TOML)")
    parser.add_argument("-o", "--output", help="write the time series to FILE (.csv or .npz)")
    parser.add_argument(
        "--mode",
        choices=("fixed", "continuous"),
        default="fixed",
        help="fixed: sample-and-hold at the communication period (the bus's information "
        "pattern, default); continuous: solve_ivp (BDF) on the paper's continuous system",
    )
    parser.add_argument(
        "--estimator",
        choices=("ppc", "linear", "prescribed_time"),
        help="run only this estimator instead of the scenario's estimator and its comparators",
    )
    add_result_arguments(parser)
    parser.set_defaults(func=run)


def _output_path(base: Path, kind: str, main_kind: str) -> Path:
    return base if kind == main_kind else base.with_name(f"{base.stem}.{kind}{base.suffix}")


def run(args: argparse.Namespace) -> int:
    from bus_sim.metrics import format_table
    from bus_sim.outcome import evaluate_trace
    from bus_sim.outpath import atomic_output, check_output_path
    from bus_sim.reference import check_memory, simulate, simulate_all
    from hil_scenarios.loader import load_scenario
    from hil_scenarios.variants import cut_duration

    scenario = cut_duration(load_scenario(args.scenario), args.duration_h)
    check_summary_path(args)
    kinds = (
        {args.estimator}
        if args.estimator
        else {scenario.estimator.kind, *scenario.estimator.compare}
    )
    check_memory(scenario, len(kinds))  # refused before the warnings: one line
    for warning in scenario.warnings:
        print(f"bess-hil: warning: {scenario.source}: {warning}", file=sys.stderr)
    if args.output and Path(args.output).suffix not in (".csv", ".npz"):
        raise BessHilError(f"-o {args.output}: the time series is written as .csv or .npz")
    if args.output:
        check_output_path(args.output, "-o")
    started = time.perf_counter()
    try:
        if args.estimator:
            traces = {args.estimator: simulate(scenario, args.mode, args.estimator)}
        else:
            traces = simulate_all(scenario, args.mode)
    except ValueError as exc:
        raise BessHilError(f"{scenario.source}: {exc}") from exc
    elapsed = time.perf_counter() - started
    outcomes = [evaluate_trace(trace, scenario) for trace in traces.values()]
    metrics = [o.metrics for o in outcomes]
    modes = sorted({t.mode for t in traces.values()})
    print(
        f"{scenario.name}: {scenario.n} nodes, {scenario.timing.duration_h:g} h at "
        f"{scenario.timing.period_s:g} s per tick, mode {'/'.join(modes)}, {elapsed:.2f} s wall"
    )
    print(format_table(metrics, [o.verdict() for o in outcomes]))
    if outcomes[0].excluded:
        print(outcomes[0].coverage_line())
    if args.output:
        base = Path(args.output)
        main_kind = next(iter(traces))
        for kind, trace in traces.items():
            path = _output_path(base, kind, main_kind)
            with atomic_output(str(path)) as tmp:
                trace.save(tmp)
            print(f"time series ({kind}): {path}")
    main = outcomes[0]  # the scenario's estimator (or --estimator); comparators are shown
    document = main.as_json(args.check)
    document["comparators"] = {
        o.metrics.kind: {"verdict": o.verdict(), "metrics": o.as_json()["metrics"]}
        for o in outcomes[1:]
    }
    write_summary_json(args, document)
    return main.exit_code(args.check)
