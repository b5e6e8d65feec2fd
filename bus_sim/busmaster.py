"""Compatibility names: the lockstep simulator is :mod:`bus_sim.core` (engine + lockstep clock)."""

from __future__ import annotations

from bus_sim.core.engine import TickEngine, plant_frames
from bus_sim.core.lockstep import LockstepClock
from bus_sim.core.result import BusRunResult

__all__ = ["BusRunResult", "LockstepClock", "TickEngine", "plant_frames"]
