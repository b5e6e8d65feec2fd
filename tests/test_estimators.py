"""Estimator math: robustness to initialisation, funnel fallback (the tick integration of every
path: tests/test_kernel.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from bms_node.estimators import (
    XI_SATURATION,
    LinearEstimator,
    PPCEstimator,
    PrescribedTimeEstimator,
    funnel_escapes,
)
from bms_node.graph import directed_edge_arrays, ring

IDS = [1, 2, 3, 4, 5]
EDGES = ring(IDS) + [(1, 3)]
SRC, DST = (np.asarray(a) for a in directed_edge_arrays(IDS, EDGES))


def _x(t: float) -> np.ndarray:
    """A time-varying input (bounded derivative, Assumption 1)."""
    return np.array([0.06, 0.07, 0.05, 0.065, 0.055]) + 0.01 * np.sin(t + np.arange(5))


ESTIMATORS = [
    PPCEstimator(k=3e-3, k_r=5.0, rho0=1.0, rho_inf=0.005, lam=2.0),
    LinearEstimator(k=1.0, k_r=5.0),
]


@pytest.mark.parametrize("est", ESTIMATORS, ids=lambda e: e.kind)
def test_mean_of_z_decays_at_k_r_from_any_initial_z(est):
    z0 = np.array([0.02, -0.01, 0.03, 0.005, -0.004])  # mean 0.0082, not zero

    def rhs(t, z):
        xhat = z + _x(t)
        return est.derivative(t, z, xhat, xhat[DST], SRC)

    t_eval = np.linspace(0.0, 1.5, 16)
    sol = solve_ivp(rhs, (0.0, 1.5), z0, method="BDF", t_eval=t_eval, rtol=1e-11, atol=1e-14)
    assert sol.success
    expected = z0.mean() * np.exp(-est.k_r * t_eval)
    np.testing.assert_allclose(sol.y.mean(axis=0), expected, rtol=1e-6)


def test_funnel_escape_is_bounded_and_reported():
    est = PPCEstimator(k=3e-3, k_r=5.0, rho0=0.1, rho_inf=0.005, lam=2.0)
    t = 3.0
    rho = est.funnel(t)
    diff = np.array([0.5 * rho, rho, -3.0 * rho, 1e6])
    flow = est.coupling(t, diff)
    assert np.isfinite(flow).all()
    cap = est.k / rho * math.atanh(XI_SATURATION) / (1 - XI_SATURATION**2)
    assert np.abs(flow).max() == pytest.approx(cap)
    assert list(funnel_escapes(est, t, diff)) == [1, 2, 3]
    assert est.coupling(t, np.array([1e300]))[0] == pytest.approx(cap)


def test_funnel_is_the_papers_exponential():
    est = PPCEstimator(k=3e-3, k_r=5.0, rho0=0.6, rho_inf=0.005, lam=2.0)
    assert est.funnel(0.0) == pytest.approx(0.6)
    assert est.funnel(1.0) == pytest.approx(0.595 * math.exp(-2.0) + 0.005)
    assert est.funnel(100.0) == pytest.approx(0.005)


def test_prescribed_time_gain_grows_to_its_cap():
    est = PrescribedTimeEstimator(alpha=1.0, beta=0.01, t_p=1.0, h=1.0, mu_max=20.0)
    assert est.gain(0.0) == 1.0
    assert est.gain(0.5) == pytest.approx(2.0)
    assert est.gain(0.99) == 20.0
    assert est.gain(5.0) == 20.0
