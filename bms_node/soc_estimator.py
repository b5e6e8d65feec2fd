"""A node's own SoC estimate from what its BMS measures (``Sense``: pack voltage and current).

With a physical plant and ``[sensors]`` on (hil_scenarios/sensors.py) the node is not told its
SoC: it estimates it, and its estimators and allocation use the estimate in place of E_i.
The method is the usual BMS one (Coulomb counting with an OCV correction at rest):

* **start**: the first measured voltage, taken as the pack's OCV (a pack at rest), gives the
  SoC through the inverse of the pack's OCV table (n_s x the cell's, the plant's own table);
* **Coulomb counting**: per tick, E <- E - (I_meas - bias) x dt / Q (x eta_charge when
  charging), I_meas the current measured at the tick (positive on discharge), held over the
  period before it (the set-point of the last tick flowed over it), ``bias`` the current bias
  the node was calibrated with (``[sensors] bias_a``; the sensor's own is ``current_offset_a``:
  their difference is counted up for ever);
* **OCV correction at rest**: once |I_meas - bias| has stayed below ``rest_current_a`` for
  ``rest_s`` seconds, the estimate is set from the measured voltage through the OCV table again
  (each tick while the rest lasts).

The estimate is kept in [0, 1]. Plain floats, the same arithmetic in every mode (in-process,
node processes, re-run): the estimate is a function of the Sense frames and the Sync ticks.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

S_PER_H = 3600.0


@dataclass(frozen=True)
class SocEstimatorConfig:
    """What a node knows of its pack: capacity ``q_ah`` (Ah), ``eta_charge``, the pack's OCV
    table (``ocv_soc`` increasing, ``ocv_v`` in V, made non-decreasing), and the estimator's
    settings (hil_scenarios/sensors.py)."""

    q_ah: float
    eta_charge: float
    ocv_soc: tuple[float, ...]
    ocv_v: tuple[float, ...]
    rest_current_a: float = 0.5
    rest_s: float = 600.0
    bias_a: float = 0.0

    @classmethod
    def from_scenario(cls, scenario, node_id: int) -> SocEstimatorConfig | None:
        """The estimator of node ``node_id`` of ``scenario`` (None: no ``[sensors]``)."""
        sensors = getattr(scenario, "sensors", None)
        if sensors is None:
            return None
        i = list(scenario.node_ids).index(node_id)
        p = scenario.plant.params[i]
        volts, top = [], 0.0
        for v in p.ocv.values:
            top = max(top, p.n_series * float(v))
            volts.append(top)
        return cls(
            q_ah=float(p.q_ah),
            eta_charge=float(p.eta_charge),
            ocv_soc=tuple(float(s) for s in p.ocv.soc),
            ocv_v=tuple(volts),
            rest_current_a=sensors.rest_current_a,
            rest_s=sensors.rest_s,
            bias_a=sensors.bias_a,
        )


class SocEstimator:
    """The running estimate of one node (see the module docstring)."""

    def __init__(self, config: SocEstimatorConfig) -> None:
        self.config = config
        self.reset()

    def reset(self) -> None:
        """Nothing measured (a reboot): the next measurement starts from the OCV."""
        self.soc: float | None = None
        self.rest_s = 0.0  # time at rest so far
        self.rest = False  # the last update set the estimate from the OCV

    def from_ocv(self, voltage: float) -> float:
        """The SoC at which the pack's OCV is ``voltage`` (linear between the table's points,
        held beyond them; a flat stretch: its lowest SoC)."""
        c = self.config
        v, s = c.ocv_v, c.ocv_soc
        if len(v) == 1 or voltage <= v[0]:
            return s[0]
        if voltage >= v[-1]:
            return s[bisect.bisect_left(v, v[-1])]
        k = bisect.bisect_right(v, voltage)  # v[k-1] <= voltage < v[k]
        v0, v1 = v[k - 1], v[k]
        if voltage == v0:
            return s[bisect.bisect_left(v, v0)]
        return s[k - 1] + (s[k] - s[k - 1]) * (voltage - v0) / (v1 - v0)

    def update(self, voltage: float, current: float, dt_s: float) -> float:
        """The estimate after ``dt_s`` seconds at the measured ``current`` (A, positive on
        discharge), ``voltage`` (V) measured at its end."""
        c = self.config
        i = current - c.bias_a
        self.rest = False
        if self.soc is None:
            self.soc, self.rest, self.rest_s = self.from_ocv(voltage), True, 0.0
            return self.soc
        eta = c.eta_charge if i < 0.0 else 1.0
        soc = self.soc - i * eta * (dt_s / S_PER_H) / c.q_ah
        if abs(i) < c.rest_current_a:
            self.rest_s += dt_s
            if self.rest_s >= c.rest_s:
                soc, self.rest = self.from_ocv(voltage), True
        else:
            self.rest_s = 0.0
        self.soc = min(max(soc, 0.0), 1.0)
        return self.soc


__all__ = ["SocEstimator", "SocEstimatorConfig"]
