"""Compatibility names: lost-node detection is :mod:`bus_sim.core.liveness`."""

from __future__ import annotations

from bus_sim.core.liveness import (
    HEARTBEAT_LOSS,
    LostNode,
    SilenceMonitor,
    logged_losses,
    with_detected_losses,
)

__all__ = ["HEARTBEAT_LOSS", "LostNode", "SilenceMonitor", "logged_losses", "with_detected_losses"]
