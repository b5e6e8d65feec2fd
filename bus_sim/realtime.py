"""Compatibility names: the real-time clock is :mod:`bus_sim.core.realtime`, its runner
:mod:`bus_sim.runners.inprocess`, its log metrics :mod:`bus_sim.realtime_metrics`."""

from __future__ import annotations

from bus_sim.core.realtime import (
    REALTIME_SWITCH_S,
    STATS_PREFIX,
    NodeRealtime,
    RealtimeClock,
    RealtimeOptions,
    RealtimeReport,
    dbc_cycle_ms,
    parse_node_stats,
)
from bus_sim.realtime_metrics import fill_missed, realtime_metrics
from bus_sim.runners.inprocess import run_realtime_inprocess

__all__ = [
    "REALTIME_SWITCH_S",
    "STATS_PREFIX",
    "NodeRealtime",
    "RealtimeClock",
    "RealtimeOptions",
    "RealtimeReport",
    "dbc_cycle_ms",
    "fill_missed",
    "parse_node_stats",
    "realtime_metrics",
    "run_realtime_inprocess",
]
