"""``bess-hil simulate SCENARIO``: the reference runner (no CAN), metrics table, time series."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from bus_sim.cli.resultopts import add_result_arguments, check_summary_path, write_summary_json
from dbc.errors import BessHilError

if TYPE_CHECKING:
    from hil_scenarios.model import Scenario


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "simulate",
        help="run a scenario on the reference runner (all nodes at once, no CAN)",
        description="Run a scenario on the reference runner and print the metrics against the "
        "paper's bounds. Time series go to -o as CSV (one row per tick) or .npz. The runner "
        "has no bus: of the faults it models node_loss only; every other fault kind (and a "
        "[security] profile) is ignored with one warning line per kind on stderr.",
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


#: Fault kinds the reference runner models (bus_sim/reference/runner.py, ``loss_times``); it has no
#: bus, so every other kind (frame_loss, delay, corrupt, bad_crc, babble, spoof, wire_error,
#: the attacks, ...) is left out of the run, with a warning.
MODELLED_FAULTS = ("node_loss",)


def ignored_lines(scenario: Scenario) -> list[str]:
    """One warning per fault kind (and SecOC profile) the reference runner ignores, naming
    the scenario's entries of that kind."""
    by_kind: dict[str, list[int]] = {}
    for i, fault in enumerate(scenario.faults):
        if fault.kind not in MODELLED_FAULTS:
            by_kind.setdefault(fault.kind, []).append(i)
    tail = "the reference runner has no bus; run it with bess-hil run"
    lines = [
        f"{scenario.source}: {', '.join(f'faults[{i}]' for i in idx)}: {kind} ignored: {tail}"
        for kind, idx in by_kind.items()
    ]
    profile = scenario.security.profile
    if profile != "off":
        lines.append(
            f"{scenario.source}: security.profile: {profile!r} ignored (no frame is "
            f"authenticated; resilient_f is applied): {tail}"
        )
    return lines


def _check_outputs_apart(args: argparse.Namespace, kinds: set[str], main_kind: str) -> None:
    """Neither the time series (one file per estimator) nor ``--summary-json`` is the scenario
    file, and the summary is no time series: one line before the run."""
    from bus_sim.outpath import check_not_input, partial_path

    series = []
    if args.output:
        base = Path(args.output)
        main = args.estimator or main_kind
        series = [str(_output_path(base, kind, main)) for kind in sorted(kinds)]
        for path in series:
            check_not_input(path, [args.scenario], "-o", "the scenario")
    summary = args.summary_json
    if summary:
        check_not_input(summary, [args.scenario], "--summary-json", "the scenario")
        written = [p for path in series for p in (path, partial_path(path))]
        check_not_input(summary, written, "--summary-json", "the time series")


def _output_path(base: Path, kind: str, main_kind: str) -> Path:
    return base if kind == main_kind else base.with_name(f"{base.stem}.{kind}{base.suffix}")


def run(args: argparse.Namespace) -> int:
    from bus_sim.analysis.metrics import format_table
    from bus_sim.analysis.outcome import evaluate_trace
    from bus_sim.outpath import atomic_output, check_output_path
    from bus_sim.reference.runner import check_memory, simulate, simulate_all
    from hil_scenarios.loader import check_estimator_override, load_scenario
    from hil_scenarios.variants import cut_duration

    scenario = cut_duration(load_scenario(args.scenario), args.duration_h)
    check_estimator_override(scenario, args.estimator)
    check_summary_path(args)
    kinds = (
        {args.estimator}
        if args.estimator
        else {scenario.estimator.kind, *scenario.estimator.compare}
    )
    check_memory(scenario, len(kinds))  # refused before the warnings: one line
    for warning in scenario.warnings:
        print(f"bess-hil: warning: {scenario.source}: {warning}", file=sys.stderr)
    for warning in ignored_lines(scenario):
        print(f"bess-hil: warning: {warning}", file=sys.stderr)
    if args.output and Path(args.output).suffix not in (".csv", ".npz"):
        raise BessHilError(f"-o {args.output}: the time series is written as .csv or .npz")
    if args.output:
        check_output_path(args.output, "-o")
    _check_outputs_apart(args, kinds, scenario.estimator.kind)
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
    metrics = [o.metrics for o in outcomes if o.metrics is not None]
    assert len(metrics) == len(outcomes)  # a reference trace always has its metrics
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
        m.kind: {"verdict": o.verdict(), "metrics": o.as_json()["metrics"]}
        for o, m in zip(outcomes[1:], metrics[1:])
    }
    write_summary_json(args, document)
    return main.exit_code(args.check)
