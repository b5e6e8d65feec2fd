"""Power allocation with the unified discharge constraint (paper Section 2, equation (4); docs/DESIGN.md section 1).

Proportional powers in 1/h (positive = discharge), SoC as a fraction::

    discharge (Phat_i > 0):  P_i = Phat_i * (E_i - a2) / (Ehat_i - a2),  P_i = 0 once E_i <= a2
    charge    (Phat_i < 0):  P_i = Phat_i * (a1 - E_i) / (a1 - Ehat_i),  P_i = 0 once E_i >= a1

so every BESS reaches a2 (or a1) at the same time. Each node decides discharge or charge from the
sign of its own estimate Phat_i of the average power P_a.

Denominator guard: ``Ehat_i - a2`` (``a1 - Ehat_i``) is floored at ``guard`` (default 1e-4). Near
the end of a discharge the estimated average approaches a2 together with every E_i; the floor keeps
the quotient finite when the estimate reaches or crosses the limit before E_i does, and the result
is then clamped to the BESS's rating, so the set-point is always finite and within +-rating.
"""

from __future__ import annotations

import math

import numpy as np

#: Floor of the allocation denominator (SoC fraction).
DENOMINATOR_GUARD = 1e-4

MODE_IDLE = 0
MODE_DISCHARGE = 1
MODE_CHARGE = 2


def allocate(
    phat: np.ndarray | float,
    ehat: np.ndarray | float,
    soc: np.ndarray | float,
    a1: np.ndarray | float,
    a2: np.ndarray | float,
    rating: np.ndarray | float,
    guard: float = DENOMINATOR_GUARD,
) -> np.ndarray:
    """Set-points P_i (1/h) from the estimates (Phat_i, Ehat_i) and the own SoC E_i; vectorised."""
    phat = np.asarray(phat, dtype=float)
    ehat = np.asarray(ehat, dtype=float)
    soc = np.asarray(soc, dtype=float)
    discharge = phat > 0.0
    headroom = np.where(discharge, soc - a2, a1 - soc)
    average_headroom = np.maximum(np.where(discharge, ehat - a2, a1 - ehat), guard)
    power = np.where(headroom > 0.0, phat * headroom / average_headroom, 0.0)
    power = np.where(np.isfinite(power), power, 0.0)
    return np.clip(power, -np.asarray(rating), np.asarray(rating))


def allocate_one(
    phat: float,
    ehat: float,
    soc: float,
    a1: float,
    a2: float,
    rating: float,
    guard: float = DENOMINATOR_GUARD,
) -> float:
    """:func:`allocate` of one node in plain floats (1/h): the same IEEE operations in the same
    order, so the same set-point bit for bit (a NaN floor or a non-finite quotient as there)."""
    if phat > 0.0:
        headroom, average_headroom = soc - a2, ehat - a2
    else:
        headroom, average_headroom = a1 - soc, a1 - ehat
    if average_headroom < guard:  # numpy's maximum: a NaN stays NaN
        average_headroom = guard
    power = phat * headroom / average_headroom if headroom > 0.0 else 0.0
    if not math.isfinite(power):
        return 0.0
    if power < -rating:
        return -rating
    if power > rating:
        return rating
    return power


def mode_one(power: float) -> int:
    """:func:`mode_of` of one set-point."""
    if power > 0.0:
        return MODE_DISCHARGE
    return MODE_CHARGE if power < 0.0 else MODE_IDLE


def mode_of(power: np.ndarray | float) -> np.ndarray:
    """Mode value (Idle / Discharge / Charge) for set-points, as sent in the Cmd frame."""
    power = np.asarray(power)
    return np.where(power > 0.0, MODE_DISCHARGE, np.where(power < 0.0, MODE_CHARGE, MODE_IDLE))
