"""The sensor faults (``stuck``, ``drift``, ``dropout``; hil_scenarios/faults.py): what a faulty
BMS sensor makes of the values the simulator sends (bus_sim/plant/sensors.py).

Over the row's window, per BESS it hits (``node``; none: every BESS):

* ``stuck``: ``signal`` (``voltage``, ``current`` or ``load``) keeps the value measured at the
  window's first tick (noise and all), or ``value`` when the row gives one;
* ``drift``: ``signal`` gains ``rate`` x (t - t_start) (its unit per hour);
* ``dropout``: the node gets no Sense frame (its BMS holds the last values it had).

The values are changed before the frames' ranges clip them, so a drift or a stuck value saturates
at the frame's limit as a sensor at its full scale would.
"""

from __future__ import annotations

import numpy as np

#: The sensor fault kinds.
SENSOR_FAULT_KINDS = ("stuck", "drift", "dropout")
#: ``signal`` -> row of the measured values (bus_sim/plant/sensors.py).
SIGNALS = {"voltage": 0, "current": 1, "load": 2}


class SensorFaults:
    """The sensor fault rows of ``scenario``, applied tick by tick."""

    def __init__(self, scenario) -> None:
        self.specs = [s for s in scenario.fault_specs if s.kind in SENSOR_FAULT_KINDS]
        self.pos = {nid: i for i, nid in enumerate(scenario.node_ids)}
        self.period_h = scenario.timing.period_h
        self._held: dict[tuple[int, int], float] = {}  # (row, BESS) -> stuck value
        self.acted = 0  # (row, BESS, tick) triples a fault changed

    def apply(self, tick: int, values: np.ndarray, sent: np.ndarray) -> None:
        """Change ``values`` (3 x n: voltage, current, load) and ``sent`` in place."""
        for spec in self.specs:
            if not spec.active(tick):
                continue
            rows = range(len(self.pos)) if spec.node is None else (self.pos.get(spec.node, -1),)
            for i in rows:
                if i < 0:
                    continue
                self.acted += 1
                p = spec.params
                if spec.kind == "dropout":
                    sent[i] = False
                    continue
                s = SIGNALS[p.signal]
                if spec.kind == "drift":
                    values[s, i] += p.rate * (tick - spec.k0) * self.period_h
                else:  # stuck
                    key = (spec.index, i)
                    if key not in self._held:
                        self._held[key] = float(values[s, i]) if p.value is None else p.value
                    values[s, i] = self._held[key]


__all__ = ["SENSOR_FAULT_KINDS", "SIGNALS", "SensorFaults"]
