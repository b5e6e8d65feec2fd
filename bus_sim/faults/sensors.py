"""The sensor faults (``stuck``, ``drift``, ``dropout``; hil_scenarios/faults.py): what a faulty
BMS sensor makes of the values the simulator sends (bus_sim/plant/sensors.py).

Over the row's window [k0, k1), per BESS it hits (``node``; none: every BESS):

* ``stuck``: ``signal`` (``voltage``, ``current`` or ``load``) keeps the value measured at the
  window's first tick (noise and all), or ``value`` when the row gives one;
* ``drift``: ``signal`` gains ``rate`` x (t - t_start) (its unit per hour);
* ``dropout``: ``signal`` is not available: SNA in its frame (Sense's PackVoltage or
  PackCurrent, Meas's Load); the node drops the frame (an SNA drop) and holds what it had
  (a Sense: its last voltage and current; a Meas: its last load).

The values are changed before the frames' ranges clip them, so a drift or a stuck value saturates
at the frame's limit as a sensor at its full scale would. The rows act in table order (a drift
on a stuck signal drifts from the stuck value). A lost node's row changes nothing it sends but
is applied all the same, so the values do not depend on who is live.
"""

from __future__ import annotations

import math

import numpy as np

from hil_scenarios.faults import SENSOR_KINDS

#: ``signal`` -> row of the measured values (bus_sim/plant/sensors.py).
SIGNALS = {"voltage": 0, "current": 1, "load": 2}


class SensorFaults:
    """The sensor fault rows of ``scenario``, applied tick by tick."""

    def __init__(self, scenario) -> None:
        self.specs = [s for s in scenario.fault_specs if s.kind in SENSOR_KINDS]
        self.pos = {nid: i for i, nid in enumerate(scenario.node_ids)}
        self.period_h = scenario.timing.period_h
        self._held: dict[tuple[int, int], float] = {}  # (row, BESS) -> stuck value
        self.acted = 0  # (row, BESS, tick) triples a fault changed

    def __bool__(self) -> bool:
        return bool(self.specs)

    def apply(self, tick: int, values: np.ndarray) -> None:
        """Change ``values`` (3 x n: voltage, current, load) in place; NaN: not available."""
        for spec in self.specs:
            if not spec.active(tick):
                continue
            p = spec.params
            s = SIGNALS[p.signal]
            rows = range(len(self.pos)) if spec.node is None else (self.pos[spec.node],)
            for i in rows:
                self.acted += 1
                if spec.kind == "dropout":
                    values[s, i] = math.nan
                elif spec.kind == "drift":
                    values[s, i] += p.rate * (tick - spec.k0) * self.period_h
                else:  # stuck
                    key = (spec.index, i)
                    if key not in self._held:
                        self._held[key] = float(values[s, i]) if p.value is None else p.value
                    values[s, i] = self._held[key]


__all__ = ["SIGNALS", "SensorFaults"]
