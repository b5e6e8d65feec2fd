"""The ideal plant (the default): the paper's equation (2), dE_i/dt = -P_i / T, behind the
plant-model interface of :mod:`bus_sim.plant.models`.

State x = E (SoC fraction, shape (n, 1)); input u = P (1/h). One step per tick (no sub-steps):
the exact zero-order-hold step of :func:`bus_sim.plant.soc.step_limited`, the converters' SoC
cut-offs at ``a2`` (discharge) and ``a1`` (charge) included, so that a run on this model is the
run it was before models existed, bit for bit. The delivered power is the set-point where no
cut-off acts; no voltage or current.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from bus_sim.plant.models.output import PlantOutput
from bus_sim.plant.soc import PlantParams, step_limited
from hil_scenarios.plant import MODELS

#: What the scenario loader knows of this model (the ``bess_hil.plant`` entry point's object).
declaration = MODELS["ideal"]


@dataclass(frozen=True)
class IdealParams:
    a1: float
    a2: float
    h_h: float  # the step, h (one tick)
    soc: PlantParams = PlantParams()


def params(spec: Any, scenario: Any) -> IdealParams:
    return IdealParams(float(scenario.a1), float(scenario.a2), float(scenario.timing.period_h))


def with_step(p: IdealParams, h_h: float) -> IdealParams:
    return dataclasses.replace(p, h_h=h_h)


def substeps(p: IdealParams) -> int:
    return 1


def initial(p: IdealParams, soc0: np.ndarray) -> np.ndarray:
    return np.asarray(soc0, dtype=float).reshape(-1, 1).copy()


def reference(t: float, x: np.ndarray, u: np.ndarray, p: IdealParams) -> np.ndarray:
    """The converter's own set-point (1/h): the set-point itself (no lag)."""
    return np.asarray(u, dtype=float)


def step(
    t: float, x: np.ndarray, u: np.ndarray, p: IdealParams, supply: np.ndarray | None = None
) -> tuple[np.ndarray, PlantOutput]:
    """One step; ``supply`` (1/h): what the converter delivers instead of its set-point (a
    DC network's droop, bus_sim/plant/network/); then a cut-off's delivered power is the
    step's mean (the SoC it took to the cut-off over the step), not zero."""
    soc = x[:, 0]
    if supply is not None:
        power = np.asarray(supply, dtype=float)
        new, cut_a2, cut_a1 = step_limited(soc, power, p.h_h, p.soc, p.a1, p.a2)
        delivered = np.where(cut_a2 | cut_a1, (soc - new) / p.h_h, power)
        out = PlantOutput(soc=soc, delivered=delivered, limits={"a2": cut_a2, "a1": cut_a1})
        return new.reshape(-1, 1), out
    new, cut_a2, cut_a1 = step_limited(soc, u, p.h_h, p.soc, p.a1, p.a2)
    delivered = np.where(cut_a2 | cut_a1, 0.0, u)
    out = PlantOutput(soc=soc, delivered=delivered, limits={"a2": cut_a2, "a1": cut_a1})
    return new.reshape(-1, 1), out


def update(t: float, x: np.ndarray, u: np.ndarray, p: IdealParams) -> np.ndarray:
    return step(t, x, u, p)[0]


def output(t: float, x: np.ndarray, u: np.ndarray, p: IdealParams) -> PlantOutput:
    return step(t, x, u, p)[1]
