"""The paper's four cases on the reference runner, against the paper's bounds.

Bounds (Theorems 1 and 2): steady-state estimate errors <= Diam(G) * rho_inf / 2; supply-demand
mismatch <= n * Diam(G) * rho_inf / 2; all BESSs reach a2 within 1 minute of one another.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from bms_node.graph import diameter
from bus_sim.analysis.metrics import compute, format_table
from bus_sim.reference.runner import simulate, simulate_all
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario


def _assert_case1_properties(metrics, scenario, live_diameter):
    rho_inf = scenario.estimator.power.rho_inf
    assert metrics.funnel_held, metrics
    assert metrics.violations == 0
    assert metrics.bound_power == pytest.approx(live_diameter * rho_inf / 2)
    assert metrics.err_power <= metrics.bound_power
    assert metrics.err_soc <= metrics.bound_soc
    assert metrics.reach_spread_min <= 1.0
    assert all(math.isfinite(t) for t in metrics.reach_times_h)
    assert metrics.mismatch <= metrics.bound_mismatch


@pytest.fixture(scope="module")
def case1():
    return load_scenario(shipped("case1"))


@pytest.mark.parametrize("mode", ["fixed", "continuous"])
def test_case1_effectiveness(case1, mode):
    trace = simulate(case1, mode)
    m = compute(trace, case1)
    print(format_table([m]))
    _assert_case1_properties(m, case1, diameter(case1.node_ids, case1.edges))
    # no estimate ever leaves the estimator as NaN/inf
    assert np.isfinite(trace.phat).all() and np.isfinite(trace.ehat).all()


def test_case1_fixed_and_continuous_agree(case1):
    fixed = simulate(case1, "fixed")
    cont = simulate(case1, "continuous")
    # sample-and-hold at 10 s vs the continuous system: same trajectories to well under rho_inf
    assert np.abs(fixed.soc - cont.soc).max() < 1e-3
    assert np.abs(fixed.ehat - cont.ehat).max() < 5e-3


def test_case2_prescribed_time_chatters_more_than_ppc():
    scenario = load_scenario(shipped("case2"))
    traces = simulate_all(scenario, "fixed")
    assert set(traces) == {"ppc", "prescribed_time", "linear"}
    metrics = {k: compute(tr, scenario) for k, tr in traces.items()}
    print(format_table(list(metrics.values())))
    ratio = metrics["prescribed_time"].chatter_mean / metrics["ppc"].chatter_mean
    print(f"chattering ratio prescribed_time / ppc = {ratio:.0f}")
    # measured: about 180 (TV of P_i per hour 0.68 vs 0.0039)
    assert ratio > 20
    for kind in ("ppc", "prescribed_time"):
        assert metrics[kind].mismatch <= metrics[kind].bound_mismatch, kind


@pytest.mark.parametrize("mode", ["fixed", "continuous"])
def test_case3_remaining_nodes_reconverge_without_reinitialisation(mode):
    scenario = load_scenario(shipped("case3"))
    trace = simulate(scenario, mode)
    m = compute(trace, scenario)
    print(format_table([m]))
    lost = scenario.node_ids.index(3)
    assert not trace.alive[-1, lost] and trace.alive[-1].sum() == 3
    remaining = [i for i in scenario.node_ids if i != 3]
    remaining_edges = [(a, b) for a, b in scenario.edges if 3 not in (a, b)]
    _assert_case1_properties(m, scenario, diameter(remaining, remaining_edges))
    assert len(m.reach_times_h) == 3
    # right after the loss the remaining estimates are off the new averages (z_3 is gone) ...
    live = trace.alive[-1]
    k5 = np.searchsorted(trace.t, 5.0)
    e_avg = trace.soc[:, live].mean(axis=1)
    err = np.abs(trace.ehat[:, live] - e_avg[:, None]).max(axis=1)
    assert err[k5 + 1] > m.bound_soc
    # ... and return inside the bound at rate k_r, with no re-initialisation
    k_back = np.argmax(err[k5:] <= m.bound_soc) + k5
    print(f"back inside the SoC bound {(trace.t[k_back] - 5.0) * 60:.1f} min after the loss")
    assert trace.t[k_back] - 5.0 < 1.5


@pytest.mark.parametrize("mode", ["fixed", "continuous"])
def test_case4_scalability(mode):
    scenario = load_scenario(shipped("case4"))
    assert scenario.n == 12
    trace = simulate(scenario, mode)
    m = compute(trace, scenario)
    print(format_table([m]))
    _assert_case1_properties(m, scenario, diameter(scenario.node_ids, scenario.edges))


def test_too_coarse_period_reports_violations_and_stays_finite(case1):
    coarse = dataclasses.replace(
        case1, timing=dataclasses.replace(case1.timing, period_s=600.0, substeps=1)
    )
    trace = simulate(coarse, "fixed")
    m = compute(trace, coarse)
    assert not m.funnel_held
    assert m.violations > 0 and len(trace.violations) == m.violations
    first = trace.violations[0]
    assert first.value >= 1.0 and first.edge in coarse.edges and first.channel in ("power", "soc")
    for arr in (trace.phat, trace.ehat, trace.power, trace.soc, trace.xi_power, trace.xi_soc):
        assert np.isfinite(arr).all()


def _step_load_scenario(on_escape: str, duration_h: float = 10.0):
    """Case 1 with node 1's load stepping 0.06 -> 0.168 (1.8 x) at t = 4 h (breaks Assumption 1)."""
    from hil_scenarios.loader import loads_scenario

    text = shipped("case1").read_text()
    first = next(ln for ln in text.splitlines() if ln.startswith("load = "))
    text = text.replace(
        first, 'load = { kind = "steps", times = [0.0, 4.0], values = [0.06, 0.168] }', 1
    )
    text = text.replace('rho0 = "auto"', f'rho0 = "auto"\non_escape = "{on_escape}"')
    text = text.replace("duration_h = 10.0", f"duration_h = {duration_h}")
    return loads_scenario(text, source="step.toml")


def test_step_load_escape_is_counted_and_the_reopened_funnel_recovers():
    scenario = _step_load_scenario("reopen")
    assert any("Assumption 1" in w for w in scenario.warnings)
    trace = simulate(scenario, "fixed")
    times = [v.t for v in trace.violations]
    assert times and min(times) == pytest.approx(4.0, abs=2 * scenario.timing.period_h)
    # measured: the last escape at 5.51 h; the paper's funnel holds again from there on
    assert max(times) < 6.0
    late = trace.t > 6.0
    assert trace.xi_power[late].max() < 1.0
    live_mean = trace.load.mean(axis=1, keepdims=True)
    assert np.abs(trace.phat[late] - live_mean[late]).max() <= 2 * 0.005 / 2
    m = compute(trace, scenario)
    assert m.reach_spread_min <= 1.0  # all still reach a2 together (measured 0.12 min)


def test_step_load_with_saturation_only_never_recovers():
    trace = simulate(_step_load_scenario("saturate"), "fixed")
    assert max(v.t for v in trace.violations) == pytest.approx(trace.t[-1])
    assert np.isfinite(trace.phat).all()
