"""Metrics that do not apply to a run say so and never fail ``--check``."""

from __future__ import annotations

import dataclasses
import math

import pytest

from bus_sim.analysis.metrics import compute, format_table
from bus_sim.cli import main
from bus_sim.reference.runner import simulate
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario


def case1_cut(tmp_path, hours: float):
    text = shipped("case1").read_text(encoding="utf-8")
    path = tmp_path / f"case1_{hours:g}h.toml"
    path.write_text(text.replace("duration_h = 10.0", f"duration_h = {hours}"), encoding="utf-8")
    return path


def test_bus_run_without_a2_passes_check_and_says_not_reached(tmp_path, capsys):
    """Case 1 cut to 5 h: the steady state (from 3.55 h) is checked, no BESS reaches a2."""
    rc = main(["run", str(case1_cut(tmp_path, 5)), "-o", str(tmp_path / "c.mcap"), "-q", "--check"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "not reached" in out and "n/a (a2 not reached)" in out
    verdict = next(line for line in out.splitlines() if line.startswith("verdict"))
    assert "all within paper bounds" in verdict and "outside" not in verdict
    assert "n/a for this run: a2 spread" in verdict


def test_too_short_a_run_computes_only_the_funnel(tmp_path):
    scenario = load_scenario(case1_cut(tmp_path, 0.2))
    m = compute(simulate(scenario, "fixed"), scenario)
    assert m.checks == {
        "funnel held": True,
        "power estimate error": None,
        "SoC estimate error": None,
        "a2 reached within 1 min": None,
        "supply-demand mismatch": None,
    }
    assert m.within_bounds == {"funnel held": True}
    table = format_table([m])
    assert "3.55 (not reached)" in table and "not reached (run ends at 0.2 h)" in table
    assert main(["simulate", str(case1_cut(tmp_path, 0.2)), "--check"]) == 0


@pytest.fixture(scope="module")
def full_case1():
    scenario = load_scenario(shipped("case1"))
    return compute(simulate(scenario, "fixed"), scenario)


def test_computed_metrics_still_fail(full_case1):
    m = full_case1
    assert all(ok is True for ok in m.checks.values())  # the full run: everything applies
    bad = dataclasses.replace(m, err_power=2 * m.bound_power)
    assert bad.within_bounds["power estimate error"] is False
    assert "outside: power estimate error" in format_table([bad])
    spread = dataclasses.replace(m, reach_spread_min=3.0)
    assert spread.checks["a2 reached within 1 min"] is False


def test_some_reached_a2_is_judged_by_its_lower_bound(full_case1):
    m = full_case1
    first = min(m.reach_times_h)
    times = [first] + [math.nan] * (len(m.reach_times_h) - 1)
    # the run ends 30 s after the first BESS reached a2: the spread is at least 0.5 min, unknown
    soon = dataclasses.replace(m, reach_times_h=times, t_end_h=first + 0.5 / 60)
    assert soon.checks["a2 reached within 1 min"] is None
    assert ">= 0.500 (3 not reached)" in format_table([soon])
    # the run ends 5 min after it: the spread is already more than 1 min
    late = dataclasses.replace(m, reach_times_h=times, t_end_h=first + 5 / 60)
    assert late.checks["a2 reached within 1 min"] is False
