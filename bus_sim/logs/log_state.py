"""Read ``/node/state`` (event-triggered Est, :mod:`bus_sim.runners.node_state`) into a trace.

The nodes' internal estimates of every tick replace the values held from their last Est frame,
so the metrics (steady-state errors, |xi| per edge) are those of every node at every tick.
"""

from __future__ import annotations

import numpy as np

from bus_sim.logs.runlog import BUS_TOPIC, STATE_TOPIC
from bus_sim.mcaplog import iter_json
from dbc.errors import LogFileError


def read_node_state(path: str, ticks: list[int], pos: dict[int, int], arrays: dict,
                    fresh: np.ndarray, records: list | None = None) -> np.ndarray:  # fmt: skip
    """Fill ``arrays["phat"]``, ``arrays["ehat"]`` and ``fresh`` (K, n) in place from the
    log's ``/node/state`` (``records``: its records, already read; else read from ``path``);
    return est_sent (K, n) bool. A log without it is refused."""
    row_of = {k: r for r, k in enumerate(ticks)}
    est_sent = np.zeros(fresh.shape, dtype=bool)
    seen = 0
    if records is None:
        records = [rec for _topic, _t, rec in iter_json(path, STATE_TOPIC)]
    for rec in records:
        r = row_of.get(int(rec["tick"]))
        if r is None:
            continue
        seen += 1
        for nid, p, e, sent in zip(rec["node_ids"], rec["phat"], rec["ehat"], rec["est_sent"]):
            i = pos.get(nid)
            if i is None or p is None or e is None:
                continue
            arrays["phat"][r, i], arrays["ehat"][r, i] = p, e
            fresh[r, i] = True
            est_sent[r, i] = bool(sent)
    if not seen:
        raise LogFileError(f"{path}: an event-triggered run's log without {STATE_TOPIC}")
    return est_sent


def read_bus_offered(path: str, ticks, channel: str | None = None) -> np.ndarray | None:
    """The offered load per tick of ``channel`` (default: the first logged) from ``/sim/bus``,
    aligned with ``ticks`` (0 where absent); ``None`` for a log without ``/sim/bus``."""
    row_of = {int(k): r for r, k in enumerate(ticks)}
    out = np.zeros(len(row_of))
    seen = False
    for _topic, _t, rec in iter_json(path, BUS_TOPIC):
        if channel is None:
            channel = rec.get("channel")
        r = row_of.get(int(rec["tick"]))
        if r is not None and rec.get("channel") == channel:
            out[r] = float(rec.get("offered", rec.get("load", 0.0)))
            seen = True
    return out if seen else None
