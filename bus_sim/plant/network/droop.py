"""The laws at a bus: the converter's droop (its output against its bus voltage) and the local
load's model (its power against the bus voltage), each with its derivative for Newton's method.

Units: voltages in V, powers in W (positive: the converter delivers into the bus, the load
draws from it), droop gains ``inv_m`` = 1 / m_i in W/V.

**The converter** (docs/DESIGN.md "The DC network's control law"): with its reference P*_i
(the converter's own lagged, ramp-limited set-point in W) it delivers

    P_i(V_i) = clip(P*_i + (V_nom - V_i) / m_i, lo_i, hi_i),

no integrator: at V_i = V_nom it delivers exactly its set-point, and it takes a share of any
mismatch in proportion to 1 / m_i. ``lo_i``, ``hi_i`` are its bounds over the sub-step (the
rating, the SoC cut-offs, what the pack could deliver; 0, 0 for a lost node).

**The load** of profile value P0_i (its power at V_nom, W), below ``v_low`` a resistance
continuous at ``v_low``:

    power       P0                     (V >= v_low),  P0 (V / v_low)^2              below
    current     P0 V / V_nom           (V >= v_low),  P0 V^2 / (V_nom v_low)        below
    resistance  P0 (V / V_nom)^2
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: The load models, by name (hil_scenarios/network.py ``load``).
POWER, CURRENT, RESISTANCE = "power", "current", "resistance"


def converter(
    v: np.ndarray,
    p_ref: np.ndarray,
    inv_m: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    v_nom: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P_i, dP_i/dV_i, saturated) of every converter at bus voltages ``v`` (module
    docstring): W, W/V, and the mask of those at a bound (their derivative is 0)."""
    raw = p_ref + (v_nom - v) * inv_m
    p = np.minimum(np.maximum(raw, lo), hi)
    sat = (raw <= lo) | (raw >= hi)
    return p, np.where(sat, 0.0, -inv_m), sat


class LoadLaw:
    """The load models of every bus (module docstring): ``law(p0, v) -> (P, dP/dV)``, W and
    W/V, and ``law.factor(v)``: P / P0 (what the node's load sensor reads of its profile)."""

    def __init__(self, kinds: Sequence[str], v_nom: float, v_low: float) -> None:
        self.v_nom = float(v_nom)
        self.v_low = float(v_low)
        k = np.asarray(kinds)
        self.current = k == CURRENT
        self.resistance = k == RESISTANCE
        self.all_power = not (self.current.any() or self.resistance.any())
        self._one, self._zero = np.ones(len(k)), np.zeros(len(k))

    def shape(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P / P0, d(P / P0)/dV) at bus voltages ``v``."""
        vn, vl = self.v_nom, self.v_low
        if self.all_power and v.min(initial=vl) >= vl:  # the usual case: P = P0
            return self._one, self._zero
        above = v >= vl
        f = np.where(above, 1.0, (v / vl) ** 2)
        df = np.where(above, 0.0, 2.0 * v / (vl * vl))
        if self.all_power:
            return f, df
        f = np.where(self.current, np.where(above, v / vn, v * v / (vn * vl)), f)
        df = np.where(self.current, np.where(above, 1.0 / vn, 2.0 * v / (vn * vl)), df)
        f = np.where(self.resistance, (v / vn) ** 2, f)
        df = np.where(self.resistance, 2.0 * v / (vn * vn), df)
        return f, df

    def __call__(self, p0: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        f, df = self.shape(v)
        return p0 * f, p0 * df

    def factor(self, v: np.ndarray) -> np.ndarray:
        return self.shape(v)[0]
