"""Metrics of a real-time run log: liveness by the simulator's rule, detected losses."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from bus_sim.analysis.metrics import compute
from bus_sim.core.liveness import HEARTBEAT_LOSS, with_detected_losses
from bus_sim.logs.log_trace import load_run
from bus_sim.logs.runlog import EVENTS_TOPIC
from bus_sim.logs.trace import Trace
from bus_sim.mcaplog import iter_json


def fill_missed(trace: Trace, events: list[dict]) -> Trace:
    """A real-time log's trace with the liveness of the simulator's rule, not of one window.

    In lockstep a node is live at tick k when its Cmd(k) is in the log. In real time a Cmd
    frame may be late or missed (it is counted as such) while the node is still on the bus;
    taking such a node out of the averages for one window would make the averages jump. Here
    a node is live from its first Cmd until it is declared lost (``heartbeat_loss``, from the
    tick after it was last heard) and again after a ``node_rejoin``; in a window without its
    Cmd its set-point is held (the plant held it too), as its estimates already are.
    """
    t = trace.t
    alive = trace.alive.copy()
    power = trace.power.copy()
    pos = {nid: i for i, nid in enumerate(trace.node_ids)}
    down = np.zeros_like(alive)
    for i in range(alive.shape[1]):
        seen = np.flatnonzero(trace.alive[:, i])
        if seen.size == 0:
            continue
        live = np.zeros(len(t), dtype=bool)
        live[seen[0] :] = True
        alive[:, i] = live
    spans: dict[int, list[list[float]]] = {}
    for rec in sorted(events, key=lambda r: r["t_h"]):
        nid = rec.get("node")
        if nid not in pos:
            continue
        if rec["kind"] == HEARTBEAT_LOSS:
            start = float(rec.get("detail", {}).get("t_silent_h", rec["t_h"]))
            spans.setdefault(nid, []).append([start, math.inf])
        elif rec["kind"] == "node_rejoin":
            for span in spans.get(nid, []):
                span[1] = min(span[1], float(rec["t_h"]))
        elif rec["kind"] == "node_loss":
            spans.setdefault(nid, []).append([float(rec["t_h"]), math.inf])
    for nid, intervals in spans.items():
        for start, end in intervals:
            down[:, pos[nid]] |= (t >= start - 1e-12) & (t < end - 1e-12)
    alive &= ~down
    for i in range(alive.shape[1]):
        for r in range(1, len(t)):
            if alive[r, i] and not trace.alive[r, i]:
                power[r, i] = power[r - 1, i]
    return dataclasses.replace(trace, alive=alive, power=np.where(alive, power, 0.0))


def realtime_metrics(path: str):
    """``(LoggedRun, Metrics)`` of a real-time log: :func:`fill_missed`, detected losses."""
    logged = load_run(path)
    events = [rec for _, _, rec in iter_json(path, EVENTS_TOPIC)]
    losses = [rec for rec in events if rec.get("kind") == HEARTBEAT_LOSS]
    trace = fill_missed(logged.trace, events)
    logged.trace = trace
    return logged, compute(trace, with_detected_losses(logged.scenario, losses))
