"""The reference runner's event-triggered Est (:mod:`bms_node.trigger`), for the whole network.

Per node the values it last sent (as its neighbours decode them), the tick it sent them and
the tick it was last heard (Est or Heartbeat); :func:`bus_sim.reference.runner.simulate` in fixed
mode asks it which edges are live, what the neighbours hold and what each node's own side is,
and hands it every tick's estimates. The rule and the decoded values are those of
:class:`bms_node.node.BmsNode` (the same functions), so a bus run and the reference agree bit
for bit.
"""

from __future__ import annotations

import numpy as np

from bms_node.node import ESTIMATE_LIMIT
from bms_node.trigger import (
    HEARTBEAT_TICKS,
    Communication,
    as_sent,
    heartbeat_due,
    liveness_ticks,
    should_send,
)
from dbc.codec import get_codec


class EventComm:
    """Communication state of ``ids`` under ``comm`` (see the module docstring)."""

    def __init__(self, comm: Communication, ids: list[int], silence_ticks: int) -> None:
        n = len(ids)
        self.comm = comm
        self.ids = ids
        self.codec = get_codec()
        self.limit = liveness_ticks(comm, silence_ticks, HEARTBEAT_TICKS)
        self.sent = np.zeros((2, n))  # (power, SoC) last sent, as decoded
        self.sent_tick: list[int | None] = [None] * n
        self.heard = np.full(n, -(10**9))  # tick each node was last heard (Est or Heartbeat)
        self.ever = np.zeros(n, dtype=bool)  # has sent an Est
        self.est_sent = np.zeros(n, dtype=int)  # Est frames sent per node
        self.sent_log: list[np.ndarray] = []  # per tick, which nodes sent an Est

    def edge_on(self, k: int, src: np.ndarray, dst: np.ndarray, alive: np.ndarray) -> np.ndarray:
        """Directed edges whose neighbour is live for the step to tick ``k``."""
        return alive[src] & self.ever[dst] & ((k - 1) - self.heard[dst] < self.limit)

    def after_tick(self, k, phat, ehat, alive, rho: tuple[float, float], xi=None) -> None:
        """Tick ``k``'s estimates are formed: the trigger decides who sends."""
        sent_now = np.zeros(len(self.ids), dtype=bool)
        for i, nid in enumerate(self.ids):
            if not alive[i]:
                continue
            moved = (abs(phat[i] - self.sent[0, i]), abs(ehat[i] - self.sent[1, i]))
            margin = (0.0, 0.0) if xi is None else (float(xi[0, i]), float(xi[1, i]))
            if should_send(self.comm, k, self.sent_tick[i], moved, rho, margin):
                self.sent[:, i] = as_sent(self.codec, nid, phat[i], ehat[i], ESTIMATE_LIMIT)
                self.sent_tick[i] = k
                self.ever[i] = sent_now[i] = True
                self.est_sent[i] += 1
            if sent_now[i] or heartbeat_due(self.comm, k, nid, HEARTBEAT_TICKS):
                self.heard[i] = k
        self.sent_log.append(sent_now)
