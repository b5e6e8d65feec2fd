"""The BMS's sensors (``[sensors]``, hil_scenarios/sensors.py): what each node is sent of its pack.

Per tick, every BESS in node order: the true pack voltage, current and local load plus the
stated offset and seeded Gaussian noise (one generator, ``seed``; a (3, n) draw per tick, also
for nodes lost or without a frame, so the noise of a tick does not depend on who is live), then
the sensor faults acting at that tick (``stuck``, ``drift``, ``dropout``: :mod:`bus_sim.faults.sensors`),
clipped to the Sense and Meas frames' ranges; the codec's encoding quantises them to the frames'
grids (1 mV, 1 mA, 1e-5/h). A value a ``dropout`` made unavailable is NaN here and SNA in its
frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from hil_scenarios.sensors import I_MAX_FRAME, V_MAX_FRAME

#: The Meas Load signal's range, 1/h.
LOAD_RANGE = (-5.0, 5.48574)


@dataclass
class Measured:
    """One tick's measurements per BESS (node order); NaN: not available (SNA in its frame)."""

    voltage: np.ndarray
    current: np.ndarray
    load: np.ndarray


class SensorSet:
    """The sensors of every BESS of ``scenario`` (its ``sensors`` spec, not None)."""

    def __init__(self, scenario, faults: Any = None) -> None:
        spec = scenario.sensors
        assert spec is not None
        self.spec = spec
        self.n = len(scenario.nodes)
        self.ids = list(scenario.node_ids)
        self.rng = np.random.default_rng(spec.seed)
        self.sigma = np.array([spec.voltage_noise_v, spec.current_noise_a, spec.load_noise])
        self.offset = np.array([spec.voltage_offset_v, spec.current_offset_a, spec.load_offset])
        sec = scenario.security
        profile = sec.profile if sec.on else None
        self.v_top = V_MAX_FRAME.get(profile, V_MAX_FRAME[None])
        #: the sensor faults (bus_sim/faults/sensors.py, given by the engine: the plant layer
        #: does not import the fault layer); None: none
        self.faults = faults

    def measure(
        self, tick: int, voltage: np.ndarray, current: np.ndarray, load: np.ndarray
    ) -> Measured:
        """The tick's measurements of the true ``voltage`` (V), ``current`` (A) and ``load``
        (1/h), per BESS."""
        noise = self.rng.standard_normal((3, self.n))
        true = np.vstack([voltage, current, load]).astype(float)
        values = true + self.offset[:, None] + self.sigma[:, None] * noise
        if self.faults:
            self.faults.apply(tick, values)
        return Measured(
            voltage=np.clip(values[0], 0.0, self.v_top),
            current=np.clip(values[1], -I_MAX_FRAME, I_MAX_FRAME),
            load=np.clip(values[2], *LOAD_RANGE),
        )


__all__ = ["LOAD_RANGE", "Measured", "SensorSet"]
