"""Faults the bus simulator applies: random frame loss, deterministic by construction.

``frame_loss`` (params ``rate`` in [0, 1), ``seed`` int, optional ``node``; window
``t_start_h`` .. ``t_end_h``) is applied on both sides of the bus:

* the simulator does not send a ``Meas`` frame with probability ``rate``
  (:class:`MeasLoss`, one numpy Generator per fault seeded from ``(seed, 0)``, one draw per
  Meas frame of the window, in the order the simulator builds them);
* a node does not receive a frame it listens to with probability ``rate``
  (:class:`RxLoss`, the :class:`bms_node.agent.NodeAgent` ``rx_filter`` hook). The frame is on
  the bus and in the log; only that receiver misses it. One Generator per (fault, node,
  frame id), seeded from ``(seed, node, frame id)``, one draw per received frame of that id.
  The frames of one sender reach a receiver in the order they were sent, so the draws do
  not depend on how the threads interleave and two runs lose the same frames.

``Sync`` frames are never lost: they are the lockstep clock, and a node that misses one
sends no ``Cmd``, which costs the simulator its wall-clock reply timeout per miss. A node's
window is judged by the tick of the last Sync it handled. With ``node`` given, only that
node's Meas frames and receptions are hit; without, every node's.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import can
import numpy as np

from bms_node.codec import get_codec


@dataclass(frozen=True)
class LossSpec:
    rate: float
    seed: int
    t0_h: float
    t1_h: float
    node: int | None

    def active(self, t_h: float) -> bool:
        return self.t0_h <= t_h < self.t1_h

    def hits(self, node_id: int) -> bool:
        return self.node is None or self.node == node_id


def loss_specs(scenario) -> list[LossSpec]:
    out = []
    for f in scenario.faults:
        if f.kind != "frame_loss":
            continue
        rate = float(f.params.get("rate", 0.0))
        if not 0.0 <= rate < 1.0:
            raise ValueError(f"frame_loss rate {rate} is outside [0, 1)")
        end = f.t_end_h if f.t_end_h is not None else float("inf")
        out.append(LossSpec(rate, int(f.params.get("seed", 0)), f.t_start_h, end, f.node))
    return out


class MeasLoss:
    """Simulator side: which Meas frames are not sent."""

    def __init__(self, scenario) -> None:
        self.specs = loss_specs(scenario)
        self.rngs = [np.random.default_rng([s.seed, 0]) for s in self.specs]
        self.lost = 0

    def drop(self, t_h: float, node_id: int) -> bool:
        out = False
        for spec, rng in zip(self.specs, self.rngs):
            if spec.active(t_h) and spec.hits(node_id) and rng.random() < spec.rate:
                out = True
        self.lost += out
        return out


class RxLoss:
    """Node side: ``rx_filter`` for a NodeAgent; returns False for a frame to lose."""

    def __init__(self, scenario, node_id: int) -> None:
        self.specs = [s for s in loss_specs(scenario) if s.hits(node_id)]
        self.node_id = node_id
        self.period_h = scenario.timing.period_h
        self.sync_id = get_codec().frame_id("Sync")
        self._rngs: dict[tuple[int, int], np.random.Generator] = {}
        self.lost: Counter[int] = Counter()  # by frame id

    def __bool__(self) -> bool:
        return bool(self.specs)

    def __call__(self, msg: can.Message, node) -> bool:
        fid = msg.arbitration_id
        if fid == self.sync_id:
            return True
        t_h = (node.last_tick if node.last_tick is not None else 0) * self.period_h
        keep = True
        for i, spec in enumerate(self.specs):
            rng = self._rngs.get((i, fid))
            if rng is None:
                rng = self._rngs[(i, fid)] = np.random.default_rng([spec.seed, self.node_id, fid])
            if rng.random() < spec.rate and spec.active(t_h):
                keep = False
        if not keep:
            self.lost[fid] += 1
        return keep
