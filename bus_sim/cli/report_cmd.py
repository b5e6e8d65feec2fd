"""``bess-hil report INPUT -o DIR``: the paper's figures and the metrics table of a run.

INPUT is either

- an MCAP log of ``bess-hil run`` (read with :func:`bus_sim.logs.log_trace.load_run`): the figures
  show the bus run; when the scenario has ``compare`` estimators, the bus ran only one of them,
  so the others are run here on the reference runner and labelled "(reference)"; or
- a scenario file (``.toml``): every trace (the estimator and its comparators) comes from the
  reference runner in ``--mode``; or
- a campaign table of ``bess-hil sweep`` (``.csv``, ``.parquet``): heat maps and a summary
  (:mod:`bus_sim.campaign.maps`).

The summary (``DIR/index.md`` and ``DIR/index.html``) embeds every figure and holds the metrics
table; its path is printed. A log cut short (a killed run) still gives a report of the part
that was written; a warning on stderr and a note in the summary say so.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from dbc.errors import BessHilError, LogFileError

if TYPE_CHECKING:
    from bus_sim.analysis.outcome import Outcome
    from hil_scenarios.model import Scenario

#: File suffixes read as scenario files; anything else is read as a log.
SCENARIO_SUFFIXES = (".toml",)
#: File suffixes read as campaign tables of ``bess-hil sweep`` (heat maps, bus_sim/campaign/maps.py).
CAMPAIGN_SUFFIXES = (".csv", ".parquet")
#: Figure formats (as bus_sim.report.figures.FORMATS, without importing matplotlib for --help).
FIGURE_FORMATS = ("png", "svg", "pdf")


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "report",
        help="figures like the paper's and the metrics of a run log or a scenario",
        description="Write figures (PNG, SVG or PDF: --format) like the paper's Section 5 (SoC and estimates, power and "
        "estimates, consensus errors in the funnel, supply and demand, and for a scenario with "
        "comparators the estimators side by side) and a Markdown/HTML summary with the metrics "
        "table. INPUT is an MCAP log of 'bess-hil run' or a scenario file (.toml), which is "
        "then run on the reference runner.",
    )
    parser.add_argument(
        "input",
        metavar="INPUT",
        help="MCAP log of a run, a scenario (.toml) or a campaign table (.csv, .parquet)",
    )
    parser.add_argument("-o", "--output", required=True, metavar="DIR", help="output directory")
    parser.add_argument(
        "--mode",
        choices=("fixed", "continuous"),
        default="fixed",
        help="reference runner mode for a scenario input and for the comparators of a log "
        "(default fixed: sample-and-hold at the communication period, the bus's pattern)",
    )
    parser.add_argument("--title", help="heading of the summary")
    parser.add_argument(
        "--format",
        default="png",
        metavar="FMT[,FMT]",
        help="figure formats, comma-separated, of png, svg, pdf (default png)",
    )
    parser.set_defaults(func=run)


def _reference(scenario: Scenario, mode: str, kind: str | None = None):
    from bus_sim.reference.runner import DISCONTINUOUS_KINDS, simulate, simulate_all

    try:
        if kind is None:
            return simulate_all(scenario, mode)
        return simulate(scenario, "fixed" if kind in DISCONTINUOUS_KINDS else mode, kind)
    except ValueError as exc:
        raise BessHilError(f"{scenario.source}: {exc}") from exc


def _from_scenario(path: str, mode: str) -> tuple[Scenario, dict, list[str]]:
    from hil_scenarios.loader import load_scenario

    scenario = load_scenario(path)
    for warning in scenario.warnings:
        print(f"bess-hil: warning: {scenario.source}: {warning}", file=sys.stderr)
    traces = _reference(scenario, mode)
    notes = [f"all runs from the reference runner ({mode} mode), no CAN"]
    if scenario.communication.event:  # event-triggered Est: the periodic run beside it
        from hil_scenarios.variants import periodic_twin

        main = next(iter(traces))
        periodic = _reference(periodic_twin(scenario), mode)
        traces = {f"{main}, event": traces.pop(main), f"{main}, periodic": periodic[main], **traces}
    return scenario, traces, notes


def _from_log(path: str, mode: str) -> tuple[Scenario, dict, list[str], Outcome]:
    """The log's scenario, traces and notes, and its outcome (bus_sim/analysis/outcome.py: the
    metrics and verdict ``run`` and ``sim`` print for it)."""
    try:
        from bus_sim.analysis.outcome import evaluate_log
    except ImportError as exc:
        raise LogFileError(f"{path}: reading run logs is not available ({exc})") from exc
    from bus_sim.logs.log_trace import LoggedRun
    from bus_sim.logs.trace import Trace, clip_trace
    from bus_sim.mcaplog.frames import quiet_truncation
    from hil_scenarios.model import Scenario

    if not Path(path).is_file():
        raise LogFileError(f"{path}: no such file")
    try:
        with quiet_truncation():  # the report prints its own line
            outcome = evaluate_log(path)
    except BessHilError:
        raise
    except (OSError, ValueError, KeyError, EOFError) as exc:
        raise LogFileError(f"{path}: cannot read the log: {exc}") from exc
    logged = outcome.logged
    if logged is None:
        raise LogFileError(f"{path}: nothing to report: {outcome.verdict()}")
    scenario, trace = outcome.judged_scenario, outcome.trace
    # what evaluate_log gives with the log it read
    assert isinstance(logged, LoggedRun) and isinstance(trace, Trace)
    assert isinstance(scenario, Scenario)
    if trace.t.size < 2:
        raise LogFileError(f"{path}: the log holds {trace.t.size} tick(s), nothing to report")
    label = f"{trace.kind} (bus)"
    traces = {label: trace}
    notes = [f"{label}: CAN-in-the-loop run read from {path}"]
    if logged.truncated:
        why = f" ({logged.problem})" if logged.problem else ""
        note = f"log truncated{why}: figures cover the run up to t = {float(trace.t[-1]):.4g} h"
        print(f"bess-hil: warning: {path}: {note}", file=sys.stderr)
        notes.append(note)
    drops = {k: v for k, v in dict(logged.drops or {}).items() if v}
    if drops:
        notes.append(
            "frames dropped on receipt: " + ", ".join(f"{k} {v}" for k, v in sorted(drops.items()))
        )
    if trace.est_sent is not None:  # event-triggered Est: the periodic run beside it
        traces, more = event_with_periodic(path, scenario, traces, label)
        notes += more
    compare = [k for k in scenario.estimator.compare if k != trace.kind]
    for kind in dict.fromkeys(compare):
        ref = _reference(scenario, mode, kind)
        if logged.truncated:  # compare over the same span as the bus run
            ref = clip_trace(ref, float(trace.t[-1]))
        traces[f"{kind} (reference)"] = ref
    if compare:
        notes.append(
            "the bus run ran one estimator; " + ", ".join(compare) + " are from the reference "
            f"runner ({mode} mode, labelled 'reference')"
        )
    notes.append(outcome.coverage_line())
    notes += ["loss: " + loss.text() for loss in outcome.losses]
    return scenario, traces, notes, outcome


def event_with_periodic(
    path: str, scenario: Scenario, traces: dict, label: str
) -> tuple[dict, list[str]]:
    """An event-triggered log's trace with its bus load, and the same scenario with periodic
    Est run here on the simulated bus (in a temporary log) beside it, up to the log's horizon
    (its last tick: a run cut with ``--duration-h`` or killed early gets as many ticks)."""
    import dataclasses
    import tempfile

    import numpy as np

    from bus_sim.logs.log_state import read_bus_offered
    from bus_sim.logs.log_trace import load_run
    from bus_sim.runners import run_simbus
    from hil_scenarios.variants import cut_duration, periodic_twin

    event = traces[label]
    out = {f"{label}, event": dataclasses.replace(
        event, bus_offered=read_bus_offered(path, np.rint(event.t / scenario.timing.period_h)))}  # fmt: skip
    # the twin is rebuilt from the scenario's text, which holds the file's full duration
    horizon = min(float(event.t[-1]), scenario.timing.duration_h)
    periodic = cut_duration(periodic_twin(scenario), horizon, option="the log's horizon")
    with tempfile.TemporaryDirectory() as tmp:
        log = str(Path(tmp) / "periodic.mcap")
        run_simbus(periodic, log)
        per = load_run(log).trace
        ticks = np.rint(per.t / scenario.timing.period_h)
        out[f"{label}, periodic"] = dataclasses.replace(
            per, bus_offered=read_bus_offered(log, ticks)
        )
    for name, tr in traces.items():
        if name != label:
            out[name] = tr
    return out, [
        f"{label}, periodic: the same scenario with periodic Est, run on the simulated bus for this report"
    ]


def parse_formats(text: str) -> list[str]:
    """``png,svg,pdf`` -> the formats, each once; a bad name is a one-line error."""
    formats = [f.strip().lower().lstrip(".") for f in text.split(",") if f.strip()]
    bad = [f for f in formats if f not in FIGURE_FORMATS]
    if bad or not formats:
        raise BessHilError(
            f"--format {text!r}: {'unknown ' + ', '.join(bad) if bad else 'no format'}"
            f" (choose from {', '.join(FIGURE_FORMATS)})"
        )
    return list(dict.fromkeys(formats))


def run(args: argparse.Namespace) -> int:
    from bus_sim.optional import require

    formats = parse_formats(args.format)
    require("matplotlib", "matplotlib", "bess-hil report (the figures)")
    from bus_sim.report.figures import write_report

    started = time.perf_counter()
    source = args.input
    if Path(source).suffix.lower() in CAMPAIGN_SUFFIXES:
        from bus_sim.campaign.maps import write_maps

        index = write_maps(source, args.output, formats=formats, title=args.title)
        print(f"campaign maps in {time.perf_counter() - started:.1f} s: {index}")
        return 0
    if Path(source).suffix.lower() in SCENARIO_SUFFIXES:
        scenario, traces, notes = _from_scenario(source, args.mode)
        outcome = None
    else:
        scenario, traces, notes, outcome = _from_log(source, args.mode)
    out_dir = Path(args.output)
    if out_dir.exists() and not out_dir.is_dir():
        raise BessHilError(f"-o {out_dir}: exists and is not a directory")
    extra: list = []
    if outcome is not None:  # a sim --dut log: the DUTs against their reference
        from bus_sim.conformance.figure import dut_figures

        extra, dut_notes = dut_figures(source, scenario)
        notes += dut_notes
        if scenario.plant.physical:  # the plant's voltage and current (/sim/truth)
            from bus_sim.report.battery import battery_figures

            extra += battery_figures(source, scenario.name)
        if getattr(scenario, "network", None) is not None:  # the DC network (/sim/truth)
            from bus_sim.report.network import network_figures

            extra += network_figures(source, scenario)
    try:
        judged = None
        if outcome is not None:
            main = next(iter(traces))
            assert outcome.metrics is not None  # a log with ticks (_from_log) has its metrics
            judged = {main: (outcome.metrics, outcome.verdict())}
        index = write_report(
            scenario, traces, out_dir, title=args.title, notes=notes, formats=formats,
            judged=judged, extra=extra,
        )  # fmt: skip
    except OSError as exc:
        raise BessHilError(f"-o {out_dir}: cannot write the report: {exc}") from exc
    elapsed = time.perf_counter() - started
    if outcome is not None:  # the figures run and sim printed for this log
        from bus_sim.cli.summary import outcome_lines

        for line in outcome_lines(outcome):
            print(line)
    print(
        f"{scenario.name}: report of {', '.join(traces)} in {elapsed:.1f} s: "
        f"{index} (also {index.with_suffix('.html')})"
    )
    return 0
