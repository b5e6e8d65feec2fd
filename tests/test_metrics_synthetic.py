"""bus_sim.analysis.metrics.compute on hand-built traces with known, injected errors.

Every figure is checked exactly (float tolerance) against a value worked out by hand from the
definitions in the module docstring of :mod:`bus_sim.analysis.metrics`:

* settled from t = max(ln(1/SETTLE_FRACTION) / min k_r,
  ln((rho0 - rho_inf) / (FUNNEL_SETTLED rho_inf)) / lambda per channel);
* steady-state errors max_i |xhat_i - mean of the live x_i| over the settled window only;
* a2 reach times linearly interpolated between ticks at a2 + REACH_TOLERANCE, the spread in min;
* the supply window: settled and t <= first reach - SUPPLY_MARGIN_H;
* bounds Diam(G_live) rho_inf / 2 per channel and n_live Diam(G_live) rho_inf / 2 (power);
* chattering: total variation of P_i over the supply window divided by its span (h);
* a node_loss (or reboot) excludes [t_loss, t_loss + ln(1/SETTLE_FRACTION) / min k_r).

The scenario is a ring of 5 nodes (diameter 2; without node 3 a path of 4, diameter 3), ticks
of 0.01 h over 7 h. Per-channel gains differ so that a mixed-up channel shows.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus_sim.analysis.metrics import compute, settle_time
from bus_sim.logs.trace import Trace
from hil_scenarios.loader import loads_scenario

DT = 0.01  # h per tick (36 s)
K = 701  # ticks 0 .. 7 h
T = np.arange(K) * DT
LOADS = np.array([0.05, 0.06, 0.07, 0.08, 0.09])
SOC0 = [0.8, 0.7, 0.6, 0.5, 0.4]
LEVEL = 0.1 + 1e-4  # a2 = 0.1 plus REACH_TOLERANCE (1e-4 SoC)
MARGIN_H = 0.25  # SUPPLY_MARGIN_H: the window ends 15 min before the first reach
RHO_INF_P, RHO_INF_E = 0.004, 0.006

# the main scenario: settle time set by the SoC channel's funnel, ln(990) / 2 = 3.4489 h
T_SETTLE = math.log((0.6 - RHO_INF_E) / (0.1 * RHO_INF_E)) / 2.0
FIRST_SETTLED = 345  # t = 3.45 h, the first tick >= T_SETTLE
# first reach at 6.005 h (between ticks 600 and 601): window ends at 5.755 h
FIRST_REACH = 6.005
LAST_IN_WINDOW = 575  # t = 5.75 h


def _toml(
    *,
    soc0=SOC0,
    loads=LOADS,
    rho0_p=0.1,
    rho0_e=0.6,
    k_r_p=5.0,
    k_r_e=6.0,
    lam_p=2.0,
    lam_e=2.0,
    faults: str = "",
) -> str:
    nodes = "".join(
        f"\n[[nodes]]\nid = {i + 1}\nsoc0 = {s}\nload = {d}\n"
        for i, (s, d) in enumerate(zip(soc0, loads))
    )
    return f"""
name = "synthetic"
a1 = 0.9
a2 = 0.1

[timing]
duration_h = 7.0
period_s = 36.0
substeps = 20

[estimator]
kind = "ppc"
k = 3e-3

[estimator.power]
k_r = {k_r_p}
lambda = {lam_p}
rho_inf = {RHO_INF_P}
rho0 = {rho0_p}

[estimator.soc]
k_r = {k_r_e}
lambda = {lam_e}
rho_inf = {RHO_INF_E}
rho0 = {rho0_e}

[graph]
kind = "ring"
{nodes}
{faults}
"""


def _scenario(**kw):
    return loads_scenario(_toml(**kw), source="<synthetic>")


SCENARIO = _scenario()


def _ramps(reach_times=(6.005, 6.0062, 6.0071, 6.006, 6.0093)) -> np.ndarray:
    """SoC falling at 0.1 /h, node i at LEVEL at reach_times[i] (linear: interpolation exact)."""
    return LEVEL + 0.1 * (np.asarray(reach_times)[None, :] - T[:, None])


def _trace(
    scenario=SCENARIO,
    *,
    soc=None,
    load=None,
    power=None,
    phat=None,
    ehat=None,
    alive=None,
) -> Trace:
    """A trace whose estimates are the exact live averages and whose supply is the demand,
    unless given."""
    n = scenario.n
    soc = _ramps() if soc is None else soc
    load = np.tile(LOADS, (K, 1)) if load is None else load
    alive = np.ones((K, n), bool) if alive is None else alive
    n_live = alive.sum(axis=1)
    p_avg = np.where(alive, load, 0.0).sum(axis=1) / n_live
    e_avg = np.where(alive, soc, 0.0).sum(axis=1) / n_live
    # a lost node's own figures are garbage: they must not count
    phat = np.where(alive, p_avg[:, None], 1.0) if phat is None else phat
    ehat = np.where(alive, e_avg[:, None], 1.0) if ehat is None else ehat
    power = load.copy() if power is None else power
    m = len(scenario.edges)
    return Trace(
        kind="ppc",
        node_ids=list(scenario.node_ids),
        edges=list(scenario.edges),
        t=T.copy(),
        soc=soc,
        power=power,
        load=load,
        phat=phat,
        ehat=ehat,
        alive=alive,
        rho_power=np.full(K, RHO_INF_P),
        rho_soc=np.full(K, RHO_INF_E),
        xi_power=np.zeros((K, m)),
        xi_soc=np.zeros((K, m)),
    )


def test_the_grid_constants_are_what_the_tests_assume():
    assert T_SETTLE == pytest.approx(3.44885, abs=1e-5)
    assert T[FIRST_SETTLED - 1] < T_SETTLE <= T[FIRST_SETTLED]
    end = FIRST_REACH - MARGIN_H
    assert T[LAST_IN_WINDOW] <= end < T[LAST_IN_WINDOW + 1]


# ---- settling time ----------------------------------------------------------------------------


def test_settle_time_is_set_by_the_slower_funnel():
    # power: ln((0.1 - 0.004) / 0.0004) / 2 = ln(240) / 2 = 2.740 h
    # SoC:   ln((0.6 - 0.006) / 0.0006) / 2 = ln(990) / 2 = 3.449 h
    # average transient: ln(100) / min(5, 6) = 0.921 h
    assert settle_time(SCENARIO) == pytest.approx(math.log(990.0) / 2.0, rel=1e-12)
    assert compute(_trace(), SCENARIO).t_settle_h == pytest.approx(math.log(990) / 2, rel=1e-12)
    # a slower power funnel takes over: ln(240) / 0.5 = 10.96 h
    slow = _scenario(lam_p=0.5)
    assert settle_time(slow) == pytest.approx(math.log(240.0) / 0.5, rel=1e-12)


NEAR_P = [0.05, 0.051, 0.052, 0.053, 0.054]  # max edge disagreement 0.004 (ring edge 1-5)
NEAR_E = [0.5, 0.501, 0.502, 0.503, 0.504]


@pytest.mark.parametrize(("k_r_p", "k_r_e"), [(5.0, 6.0), (5.0, 3.0)])
def test_settle_time_is_the_average_transient_when_the_funnels_start_settled(k_r_p, k_r_e):
    # rho0 - rho_inf <= 10 % of rho_inf in both channels: no funnel term, ln(100) / min k_r
    sc = _scenario(
        soc0=NEAR_E, loads=NEAR_P, rho0_p=0.0043, rho0_e=0.0065, k_r_p=k_r_p, k_r_e=k_r_e
    )
    assert settle_time(sc) == pytest.approx(math.log(100.0) / min(k_r_p, k_r_e), rel=1e-12)


# ---- steady-state errors ----------------------------------------------------------------------


def test_an_exact_trace_has_no_error_and_the_bounds_of_the_graph():
    m = compute(_trace(), SCENARIO)
    assert m.err_power == pytest.approx(0.0, abs=1e-15)
    assert m.err_soc == pytest.approx(0.0, abs=1e-15)
    assert m.mismatch == pytest.approx(0.0, abs=1e-15)
    # ring of 5: diameter 2
    assert m.bound_power == pytest.approx(2 * RHO_INF_P / 2, rel=1e-12)
    assert m.bound_soc == pytest.approx(2 * RHO_INF_E / 2, rel=1e-12)
    assert m.bound_mismatch == pytest.approx(5 * 2 * RHO_INF_P / 2, rel=1e-12)


def test_power_error_injected_after_settling_is_measured_and_before_it_ignored():
    tr = _trace()
    p_avg = LOADS.mean()
    tr.phat[FIRST_SETTLED, 1] = p_avg + 3.2e-4  # first settled tick
    tr.phat[500, 3] = p_avg - 2.5e-4
    tr.phat[FIRST_SETTLED - 1, 0] = p_avg + 4e-2  # last tick before t_settle: ignored
    tr.phat[10, 2] = p_avg - 0.5  # early transient: ignored
    m = compute(tr, SCENARIO)
    assert m.err_power == pytest.approx(3.2e-4, abs=1e-15)
    assert m.err_soc == pytest.approx(0.0, abs=1e-15)


def test_soc_error_is_against_the_mean_of_the_live_socs():
    tr = _trace()
    e_avg = tr.soc[620].mean()
    tr.ehat[620, 4] = e_avg - 1.7e-3  # after the first reach: the settled window runs on
    tr.ehat[100, 0] = e_avg + 0.3  # before t_settle: ignored
    m = compute(tr, SCENARIO)
    assert m.err_soc == pytest.approx(1.7e-3, abs=1e-14)
    assert m.err_power == pytest.approx(0.0, abs=1e-15)


# ---- a2 reach times ---------------------------------------------------------------------------


def test_reach_times_are_interpolated_between_ticks_and_the_spread_is_in_minutes():
    soc = np.full((K, 5), 0.5)
    # (tick k where the SoC is first <= LEVEL, value at k-1 above LEVEL, value at k below)
    crossings = [(601, 3e-4, 1e-4), (602, 1e-4, 1e-4), (600, 2e-5, 8e-5), (605, 5e-4, 0.0)]
    for i, (k, above, below) in enumerate(crossings):
        soc[k - 1, i] = LEVEL + above
        soc[k:, i] = LEVEL - below
    soc[603, 4] = LEVEL  # exactly at the level counts as reached, at that tick
    soc[604:, 4] = LEVEL - 1e-3
    expected = [
        6.00 + 0.75 * DT,  # 3e-4 of the 4e-4 drop: three quarters of the tick
        6.01 + 0.50 * DT,
        5.99 + 0.20 * DT,
        6.05,  # lands exactly on LEVEL at tick 605
        6.03,
    ]
    m = compute(_trace(soc=soc), SCENARIO)
    assert m.reach_times_h == pytest.approx(expected, abs=1e-12)
    assert m.reach_spread_min == pytest.approx((6.05 - 5.992) * 60.0, abs=1e-9)
    assert m.reached == 5


def test_linear_ramps_reach_at_their_own_crossing_times():
    times = [6.005, 6.0062, 6.0071, 6.006, 6.0093]
    m = compute(_trace(soc=_ramps(times)), SCENARIO)
    assert m.reach_times_h == pytest.approx(times, abs=1e-10)
    assert m.reach_spread_min == pytest.approx((6.0093 - 6.005) * 60.0, abs=1e-8)


def test_a_node_that_never_reaches_makes_the_spread_infinite():
    soc = _ramps()
    soc[:, 2] = 0.3
    m = compute(_trace(soc=soc), SCENARIO)
    assert math.isnan(m.reach_times_h[2]) and m.reached == 4
    assert m.reach_spread_min == math.inf
    # the lower bound counts from the first reach to the run's end
    assert m.spread_at_least_min == pytest.approx((7.0 - 6.005) * 60.0, abs=1e-9)


# ---- supply window and mismatch ---------------------------------------------------------------


def _spikes(power, spikes):
    for k, node, value in spikes:
        power[k, node] += value
    return power


def test_mismatch_spike_just_inside_the_supply_window_counts_just_outside_not():
    load = np.tile(LOADS, (K, 1))
    power = _spikes(
        load.copy(),
        [
            (FIRST_SETTLED - 1, 0, 9e-3),  # 3.44 h, before t_settle: out
            (FIRST_SETTLED, 1, 1e-3),  # 3.45 h: in
            (LAST_IN_WINDOW, 2, -2e-3),  # 5.75 h <= 6.005 - 0.25: in
            (LAST_IN_WINDOW + 1, 3, 8e-3),  # 5.76 h: out
            (650, 4, 5e-2),  # after the first reach: out
        ],
    )
    m = compute(_trace(load=load, power=power), SCENARIO)
    assert m.reach_times_h[0] == pytest.approx(FIRST_REACH, abs=1e-10)
    assert m.mismatch == pytest.approx(2e-3, abs=1e-15)


def test_mismatch_is_the_sum_over_the_nodes_at_one_tick():
    load = np.tile(LOADS, (K, 1))
    power = _spikes(load.copy(), [(400, 0, 4e-4), (400, 3, 5e-4), (401, 1, -6e-4)])
    m = compute(_trace(load=load, power=power), SCENARIO)
    assert m.mismatch == pytest.approx(9e-4, abs=1e-15)


def test_mismatch_bound_counts_the_live_nodes_and_the_live_diameter():
    # node 3 gone from t = 2 h: 4 live nodes on the path 4-5-1-2, diameter 3
    alive = np.ones((K, 5), bool)
    alive[200:, 2] = False
    power = np.tile(LOADS, (K, 1))
    power[:, 2] = 0.0  # the lost node supplies nothing ...
    load = np.tile(LOADS, (K, 1))  # ... and its load is outside the network: not counted
    soc = _ramps()
    soc[:, 2] = 0.5
    m = compute(_trace(soc=soc, load=load, power=power, alive=alive), SCENARIO)
    assert m.bound_power == pytest.approx(3 * RHO_INF_P / 2, rel=1e-12)
    assert m.bound_soc == pytest.approx(3 * RHO_INF_E / 2, rel=1e-12)
    assert m.bound_mismatch == pytest.approx(4 * 3 * RHO_INF_P / 2, rel=1e-12)
    assert m.mismatch == pytest.approx(0.0, abs=1e-15)
    assert m.err_power == pytest.approx(0.0, abs=1e-15)  # vs the mean of the 4 live loads
    assert len(m.reach_times_h) == 4


# ---- chattering -------------------------------------------------------------------------------


def test_chattering_is_the_total_variation_per_hour_over_the_supply_window():
    amplitude = np.array([1e-3, 2e-3, 3e-3, 4e-3, 5e-3])
    sign = np.where(np.arange(K) % 2 == 0, 1.0, -1.0)[:, None]
    load = np.tile(LOADS, (K, 1))
    power = load + 0.1 * sign  # a wild zig-zag outside the window ...
    window = slice(FIRST_SETTLED, LAST_IN_WINDOW + 1)
    power[window] = load[window] + amplitude * sign[window]  # ... a known one inside
    m = compute(_trace(load=load, power=power), SCENARIO)
    # each tick a swing of 2 a over DT: 2 a / DT per hour
    assert m.chatter_max == pytest.approx(2 * 5e-3 / DT, rel=1e-9)
    assert m.chatter_mean == pytest.approx(2 * 3e-3 / DT, rel=1e-9)


def test_chattering_of_one_step_is_the_step_over_the_window_span():
    load = np.tile(LOADS, (K, 1))
    power = load.copy()
    power[400:, 1] += 0.023  # one step of 0.023 inside the window 3.45 .. 5.75 h (2.30 h)
    m = compute(_trace(load=load, power=power), SCENARIO)
    assert m.chatter_max == pytest.approx(0.023 / 2.30, rel=1e-9)
    assert m.chatter_mean == pytest.approx(0.023 / 2.30 / 5, rel=1e-9)


# ---- a lost node's re-settle window -----------------------------------------------------------

LOSS_AT = 450  # 4.5 h
RESETTLE = math.log(100.0) / 5.0  # 0.921 h: excluded until 5.421 h


def _lost_node_trace(scenario):
    alive = np.ones((K, 5), bool)
    alive[LOSS_AT:, 2] = False
    soc = _ramps()
    soc[:, 2] = 0.5
    tr = _trace(scenario, soc=soc, alive=alive)
    p_live = np.delete(LOADS, 2).mean()
    tr.phat[LOSS_AT - 1, 0] = LOADS.mean() + 1e-4  # before the loss: counted
    tr.phat[LOSS_AT, 0] = p_live + 7e-3  # at the loss: excluded
    tr.phat[542, 0] = p_live - 6e-3  # 5.42 h < 5.421 h: excluded
    tr.phat[543, 0] = p_live + 3e-4  # 5.43 h: counted
    tr.power[500, 1] += 4e-3  # a mismatch spike in the re-settle window: excluded
    tr.power[560, 1] += 5e-4
    return tr


def test_node_loss_excludes_the_resettle_window():
    sc = _scenario(faults='[[faults]]\nkind = "node_loss"\nnode = 3\nt_h = 4.5\n')
    assert T[542] < 4.5 + RESETTLE <= T[543]
    m = compute(_lost_node_trace(sc), sc)
    assert m.err_power == pytest.approx(3e-4, abs=1e-15)
    assert m.mismatch == pytest.approx(5e-4, abs=1e-15)
    assert m.bound_mismatch == pytest.approx(4 * 3 * RHO_INF_P / 2, rel=1e-12)


def test_a_fault_that_loses_no_node_excludes_nothing():
    sc = _scenario(faults='[[faults]]\nkind = "frame_loss"\nt_h = 4.5\nt_end_h = 4.6\nrate = 0.1\n')
    m = compute(_lost_node_trace(sc), sc)
    assert m.err_power == pytest.approx(7e-3, abs=1e-15)
    assert m.mismatch == pytest.approx(4e-3, abs=1e-15)
