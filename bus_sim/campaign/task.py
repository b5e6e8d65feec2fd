"""Run one campaign point (in whichever process or Dask worker gets it): :func:`run_point`.

Mode ``reference``: the reference runner's fixed-step mode (bus_sim/reference/runner.py, the bus's
information pattern, no CAN). Mode ``bus``: :func:`bus_sim.runners.run` on the simulated CAN
bus in lockstep, logged to a temporary MCAP file; the metrics come from the log, as for
``bess-hil run``. A point whose run fails gives a row with ``verdict = "error: ..."`` and no
metrics rather than stopping the campaign. Deterministic: the same task gives the same row
(but ``wall_s`` and ``worker``) in any process on any machine.
"""

from __future__ import annotations

import json
import math
import os
import socket
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bus_sim.campaign.points import Task

if TYPE_CHECKING:
    from hil_scenarios.model import Scenario

SHORT = {
    "funnel held": "funnel",
    "power estimate error": "power error",
    "SoC estimate error": "SoC error",
    "a2 reached within 1 min": "a2 spread",
    "supply-demand mismatch": "mismatch",
}


def versions() -> str:
    """bess-hil and its numerical packages, as one JSON text (the table's ``versions``)."""
    from bus_sim.logs.runlog import versions as run_versions

    return json.dumps(run_versions(), sort_keys=True, separators=(",", ":"))


def verdict(outcome) -> str:
    """``within bounds``, or ``outside: funnel, SoC error``; n/a checks in parentheses (a
    :class:`bus_sim.analysis.outcome.Outcome`: its problems, e.g. an unscripted loss, count too)."""
    metrics = outcome.metrics
    failed = (
        [SHORT.get(n, n) for n, ok in metrics.within_bounds.items() if not ok] if metrics else []
    )
    from bus_sim.analysis.outcome import grouped_by_reason

    failed += grouped_by_reason(outcome.node_problems) + list(outcome.problems)
    if outcome.incomplete:
        failed.append(outcome.incomplete)
    text = "outside: " + ", ".join(failed) if failed else "within bounds"
    if metrics is not None and metrics.not_applicable:
        text += " (n/a: " + ", ".join(SHORT.get(n, n) for n in metrics.not_applicable) + ")"
    return text


def stability_period_s(scenario: Scenario) -> float:
    """Longest period (s) whose sub-step is within the loader's explicit-integration estimate."""
    from hil_scenarios.loader import explicit_step_limits

    est = scenario.estimator
    limits = [
        lim
        for kind, _, lim in explicit_step_limits(est, scenario.node_ids, list(scenario.edges))
        if kind == est.kind
    ]
    return min(limits) * 3600.0 * scenario.timing.substeps if limits else math.nan


def _figures(m, scenario: Scenario) -> dict[str, Any]:
    finite = [x for x in m.reach_times_h if math.isfinite(x)]
    return {
        "max_xi": max(m.max_xi_power, m.max_xi_soc),
        "max_xi_power": m.max_xi_power,
        "max_xi_soc": m.max_xi_soc,
        "funnel_held": None if m.funnel_held is None else bool(m.funnel_held),
        "escapes": int(m.violations),
        "err_power": m.err_power,
        "err_soc": m.err_soc,
        "bound_power": m.bound_power,
        "bound_soc": m.bound_soc,
        "a2_first_h": min(finite) if finite else math.nan,
        "a2_spread_min": m.reach_spread_min if m.reached == len(m.reach_times_h) else math.nan,
        "mismatch": m.mismatch,
        "bound_mismatch": m.bound_mismatch,
        "chatter_max": m.chatter_max,
        "stability_period_s": stability_period_s(scenario),
    }


def _reference(scenario: Scenario) -> tuple[Any, dict[str, Any]]:
    from bus_sim.analysis.outcome import evaluate_trace
    from bus_sim.reference.runner import simulate

    return evaluate_trace(simulate(scenario, "fixed"), scenario), {}


def _bus(scenario: Scenario) -> tuple[Any, dict[str, Any]]:
    from bus_sim.analysis.outcome import evaluate_log
    from bus_sim.runners import run

    with tempfile.TemporaryDirectory(prefix="bess-hil-point-") as tmp:
        log = str(Path(tmp) / "point.mcap")
        ran = run(scenario, log, interface="simbus", progress=False)
        outcome = evaluate_log(log, ran)
    result = ran.result
    extra = {
        "meas_lost": int(result.meas_lost),
        "rx_lost": int(sum(result.node_lost.values())),
        "delay_held": int(sum(f.held for f in result.node_faults.values())),
        "late_setpoints": int(result.timeouts),
        "frames": int(result.frames),
    }
    return outcome, extra


def run_point(task: Task) -> dict[str, Any]:
    """The table row of ``task``: its metrics (those the campaign keeps), verdict, wall time."""
    from hil_scenarios.loader import loads_scenario

    started = time.perf_counter()
    row: dict[str, Any] = dict.fromkeys(task.metrics)  # None: not computed (a failed run)
    try:
        scenario = loads_scenario(
            task.text, task.source, files=dict(task.files), bus=task.mode != "reference"
        )
        outcome, extra = (_reference if task.mode == "reference" else _bus)(scenario)
        figures = (
            extra if outcome.metrics is None else {**_figures(outcome.metrics, scenario), **extra}
        )
        row.update({name: figures.get(name) for name in task.metrics})
        row["verdict"] = verdict(outcome)
    except Exception as exc:  # noqa: BLE001 - a failed point is a row, the campaign goes on
        row["verdict"] = f"error: {type(exc).__name__}: {' '.join(str(exc).split())}"
    row["wall_s"] = time.perf_counter() - started
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    row["versions"] = versions()
    return row
