"""Compatibility names: the in-process runner is :mod:`bus_sim.runners.inprocess`."""

from __future__ import annotations

from bus_sim.runners.buses import open_bus
from bus_sim.runners.inprocess import run_in_loop, run_inprocess

__all__ = ["open_bus", "run_in_loop", "run_inprocess"]
