"""Power allocation with the unified discharge constraint."""

from __future__ import annotations

import numpy as np

from bms_node.allocation import allocate, mode_of

SOC = np.array([0.8, 0.7, 0.6, 0.5])
LOAD = np.array([0.06, 0.07, 0.05, 0.065])


def test_exact_estimates_balance_supply_and_demand_and_equalise_time_to_a2():
    pa, ea = LOAD.mean(), SOC.mean()
    p = allocate(np.full(4, pa), np.full(4, ea), SOC, a1=0.9, a2=0.1, rating=1.0)
    assert abs(p.sum() - LOAD.sum()) < 1e-12
    time_to_a2 = (SOC - 0.1) / p
    assert np.ptp(time_to_a2) < 1e-12


def test_charging_fills_every_bess_at_the_same_time():
    pa = -0.05
    p = allocate(np.full(4, pa), np.full(4, SOC.mean()), SOC, a1=0.9, a2=0.1, rating=1.0)
    assert (p < 0).all()
    assert abs(p.sum() - 4 * pa) < 1e-12
    time_to_a1 = (0.9 - SOC) / -p
    assert np.ptp(time_to_a1) < 1e-12


def test_no_discharge_below_a2_and_denominator_guard_keeps_it_finite():
    p = allocate(
        np.array([0.06, 0.06, 0.06]),
        np.array([0.1, 0.05, 0.3]),  # estimate at and below a2
        np.array([0.09, 0.2, 0.1]),
        a1=0.9,
        a2=0.1,
        rating=0.5,
    )
    assert p[0] == 0.0  # E <= a2: stops
    assert p[1] == 0.5  # guarded denominator, clamped to rating
    assert p[2] == 0.0
    assert np.isfinite(p).all()
    assert list(mode_of(np.array([0.1, 0.0, -0.1]))) == [1, 0, 2]
