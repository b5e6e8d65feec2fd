"""From a run to its figures and verdict: metrics of a trace (:mod:`.metrics`), the one path
from a log or trace to metrics and verdict (:mod:`.outcome`), real-time metrics
(:mod:`.realtime_metrics`) and a log re-run through fresh nodes (:mod:`.rerun`).

May import: :mod:`bus_sim.core` (the liveness rule) and every layer below it (logs, reference,
plant, faults, helpers), ``bms_node``, ``hil_scenarios``; not the runners, the report, the
campaigns or the command line.
"""
