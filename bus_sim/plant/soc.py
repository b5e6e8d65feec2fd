"""The plant: SoC dynamics of the BESSs (paper equation (2)), as a pure model function.

State x = E (SoC fractions, shape (n,)), input u = P (proportional powers, 1/h, positive =
discharge). Time in hours (T = 1, the paper's hourly scale)::

    dE_i/dt = -P_i / T

:func:`update` is the model in the python-control style ``update(t, x, u, params)``; solvers and
loops live elsewhere (``bus_sim.reference.runner`` runs it under scipy and under a fixed-step loop, the
bus simulator under its tick loop).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PlantParams:
    """time_scale: T of equation (2) in hours; SoC is kept in [soc_min, soc_max] by the hold step."""

    time_scale: float = 1.0
    soc_min: float = 0.0
    soc_max: float = 1.0


def update(t: float, x: np.ndarray, u: np.ndarray, params: PlantParams) -> np.ndarray:
    """dE/dt (1/h) for SoC ``x`` under powers ``u``."""
    return -np.asarray(u, dtype=float) / params.time_scale


def step_held(x: np.ndarray, u: np.ndarray, dt: float, params: PlantParams) -> np.ndarray:
    """Exact SoC after ``dt`` hours with the powers held (zero-order hold), kept in range.

    A battery cannot go below empty or above full: the SoC is clipped to [soc_min, soc_max],
    which is the plant cutting the current at the physical limit.
    """
    return np.clip(x + dt * update(0.0, x, u, params), params.soc_min, params.soc_max)


def clamp_setpoints(u: np.ndarray, rating: np.ndarray) -> np.ndarray:
    """The set-points a converter can follow: each clamped to +-its rating (1/h)."""
    return np.clip(np.asarray(u, dtype=float), -rating, rating)


def step_limited(
    x: np.ndarray, u: np.ndarray, dt: float, params: PlantParams, a1: float, a2: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`step_held` with each converter's SoC limits: it stops discharging at ``a2`` and
    charging at ``a1`` whatever its set-point (within the step too: a discharge that would
    cross ``a2`` ends at ``a2``). Returns ``(x_new, cut_a2, cut_a1)``, the masks of the
    BESSs whose step a limit changed."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    free = x + dt * update(0.0, x, u, params)
    cut_a2 = (u > 0) & (free < a2)
    cut_a1 = (u < 0) & (free > a1)
    new = np.where(cut_a2, np.minimum(x, a2), free)  # at or below a2 already: no discharge
    new = np.where(cut_a1, np.maximum(x, a1), new)
    return np.clip(new, params.soc_min, params.soc_max), cut_a2, cut_a1
