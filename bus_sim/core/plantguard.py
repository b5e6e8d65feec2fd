"""The converters' own protection: set-point limits and the Cmd watchdog, per BESS.

A converter does not obey any set-point it is told (a forged Cmd of 5.0/h once drove a BESS
from SoC 0.77 to 0 in 0.42 h). Each one, whatever its Cmd frames say:

* clamps its set-point to +-its rating (``rating``, 1/h): ``rating`` clamp;
* stops discharging at ``a2`` and charging at ``a1`` (:func:`bus_sim.plant.soc.step_limited`,
  also within a step; the plant model's step applies it): ``a2`` / ``a1`` cut-off;
* has a watchdog: when no Cmd frame of its node was accepted for ``timing.watchdog_s``
  (default ``silence_ticks`` periods) it ramps its set-point to zero, full rating to zero in
  ``watchdog_s`` (linear, once per tick), instead of holding the last one for ever; the next
  accepted Cmd ends the trip.

A physical plant (bus_sim/plant/models/thevenin.py) also derates: no root of the current's
quadratic, ``v_min``, ``v_max``, ``i_max``. Every onset (a limit that starts to act on a BESS,
a watchdog trip) is a ``/sim/events`` event (kinds ``plant_clamp`` with ``reason``
rating/a2/a1, ``plant_derate`` with ``reason`` no_root/v_min/v_max/i_max, and ``watchdog``) and a count in
:attr:`PlantGuard.counts` (onsets) and :attr:`PlantGuard.ticks` ((BESS, tick) pairs acted on),
which the run summary prints. A healthy run hits none of them, except the a2 cut-off in the
last step before a2 if its zero-order-hold step would overshoot a2.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from hil_scenarios.model import Scenario

CLAMP = "plant_clamp"
WATCHDOG = "watchdog"
#: Event kind of a physical plant's derating (reasons no_root, v_min, v_max, i_max).
DERATE = "plant_derate"
#: The converters' SoC cut-offs (events of kind :data:`CLAMP`).
SOC_CUTS = ("a2", "a1")

#: ``emit(kind, node, **detail)``: log one event (the engine's log, at the tick's time).
Emit = Callable[..., None]


class PlantGuard:
    """Limits and watchdog of the converters of ``scenario`` (see the module docstring)."""

    def __init__(self, scenario: Scenario, emit: Emit) -> None:
        self.ids = list(scenario.node_ids)
        self.rating = np.array([float(n.rating) for n in scenario.nodes])
        self.a1, self.a2 = float(scenario.a1), float(scenario.a2)
        timing = scenario.timing
        self.period_s = float(timing.period_s)
        self.watchdog_s = float(timing.cmd_watchdog_s)
        self.ramp = self.rating * self.period_s / self.watchdog_s  # 1/h per tick
        n = len(self.ids)
        self.fresh = np.zeros(n, dtype=bool)  # a Cmd accepted since the last watchdog check
        self.missed = np.zeros(n, dtype=int)  # watchdog checks without a Cmd
        self.tripped = np.zeros(n, dtype=bool)
        # per reason, the converters a limit acts on now (an event marks each onset)
        self._on = {reason: np.zeros(n, dtype=bool) for reason in ("rating", "a2", "a1")}
        self.counts: Counter[str] = Counter()
        self.ticks: Counter[str] = Counter()
        self.emit = emit

    # ---------------------------------------------------------------------- set-points
    def setpoint(self, i: int, requested: float) -> float:
        """The set-point converter ``i`` takes from an accepted Cmd (clamped to its rating)."""
        self.fresh[i] = True
        if self.tripped[i]:
            self.tripped[i] = False
            self.emit(WATCHDOG, self.ids[i], phase="end", setpoint=requested)
        rating = self.rating[i]
        applied = min(max(requested, -rating), rating)
        self._note(i, "rating", applied != requested, requested=requested, applied=applied)
        return applied

    def watchdog(self, power: np.ndarray, alive: np.ndarray) -> np.ndarray:
        """Once per tick: the held set-points, those of silent converters ramped toward zero."""
        fresh = self.fresh
        self.missed = np.where(fresh, 0, self.missed + 1)
        self.fresh = np.zeros_like(fresh)
        silent = alive & (self.missed * self.period_s >= self.watchdog_s - 1e-9) & (power != 0)
        if not silent.any():
            return power
        out = power.copy()
        for i in np.flatnonzero(silent):
            if not self.tripped[i]:
                self.tripped[i] = True
                self.counts[WATCHDOG] += 1
                self.emit(
                    WATCHDOG,
                    self.ids[i],
                    phase="start",
                    held_setpoint=float(power[i]),
                    silent_s=float(self.missed[i] * self.period_s),
                    watchdog_s=self.watchdog_s,
                )
            self.ticks[WATCHDOG] += 1
            out[i] = np.sign(power[i]) * max(abs(power[i]) - self.ramp[i], 0.0)
        return out

    # ---------------------------------------------------------------------- the plant
    def limits(self, acting: dict[str, np.ndarray], power: np.ndarray, soc: np.ndarray) -> None:
        """The limits that acted on the plant over a tick (:class:`bus_sim.core.plantrun.PlantRun`:
        reason -> mask, the SoC cut-offs first), with the set-points and the SoC at the tick's
        start: an event on each onset, the counts."""
        for reason, cut in acting.items():
            on = self._on.get(reason)
            if on is None:
                on = self._on[reason] = np.zeros(len(self.ids), dtype=bool)
            if cut.any():
                self.ticks[reason] += int(cut.sum())
                for i in np.flatnonzero(cut & ~on):
                    self.counts[reason] += 1
                    kind = CLAMP if reason in SOC_CUTS else DERATE
                    self.emit(
                        kind, self.ids[i], reason=reason, setpoint=float(power[i]),
                        soc=float(soc[i]),
                    )  # fmt: skip
            self._on[reason] = cut

    def _note(self, i: int, reason: str, acting: bool, **detail) -> None:
        on = self._on[reason]
        if acting:
            self.ticks[reason] += 1
            if not on[i]:
                self.counts[reason] += 1
                self.emit(CLAMP, self.ids[i], reason=reason, **detail)
        on[i] = acting
