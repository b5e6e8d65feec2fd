"""One Sync's estimator work for a batch of nodes: gather, one kernel call, hand back.

A node's Sync handling has three phases (:class:`bms_node.node.BmsNode`): ``begin_sync``
(neighbour liveness, the step to integrate: a :class:`SyncStep`), the integration (a
:class:`SyncBatch`: the node's values as it received them in frames, into one
:func:`bms_node.kernel.integrate` call for every node of the batch), then ``estimate``, the
allocation and ``end_sync`` (answer frames). A lone node runs a batch of one;
:class:`bms_node.group.NodeGroup` one batch for all its nodes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from bms_node.kernel import integrate
from bms_node.wmsr import keep_mask

if TYPE_CHECKING:
    from bms_node.node import BmsNode


@dataclass
class SyncStep:
    """One node's step at one Sync: the tick, its live neighbours (ascending id) and, if it
    integrates, its step [t0, t0 + dt] in hours."""

    tick: int
    active: list[tuple[int, Any]]  # (neighbour id, its bms_node.node._Neighbour)
    integrate: bool = False
    t0: float = 0.0
    dt: float = 0.0


class SyncBatch:
    """Nodes integrating at one Sync, gathered into one :func:`bms_node.kernel.integrate` call.

    All nodes of a batch must have the same :attr:`BmsNode.kernel_key` (estimators and
    sub-steps) and on_escape rule. :meth:`add` each node's step, :meth:`run` once: the kernel
    integrates both channels of every node and each node takes in its part
    (:meth:`BmsNode.apply_kernel`).
    """

    def __init__(self) -> None:
        self.items: list[tuple[BmsNode, SyncStep]] = []
        self._t0: list[float] = []
        self._dt: list[float] = []
        self._z = ([], [])
        self._x = ([], [])
        self._nbr = ([], [])
        self._owner: list[int] = []
        self._starts: list[int] = []  # first edge of each node that has edges
        self._edges: list[tuple[int, Any]] = []  # (neighbour id, its state) per edge
        self._widen: tuple[list[float], ...] = ([], [], [], [])  # extra_p, t_p, extra_e, t_e
        self._own = ([], [])  # event-triggered Est: each node's own last-sent values

    def add(self, node: BmsNode, step: SyncStep) -> None:
        idx = len(self.items)
        self.items.append((node, step))
        self._t0.append(step.t0)
        self._dt.append(step.dt)
        self._z[0].append(node.z_power)
        self._z[1].append(node.z_soc)
        self._x[0].append(node.x_prev_power)
        self._x[1].append(node.x_prev_soc)
        self._own[0].append(node.sent[0])
        self._own[1].append(node.sent[1])
        active = step.active
        if active:
            self._starts.append(len(self._owner))  # where this node's edges begin
        self._edges.extend(active)
        self._owner.extend([idx] * len(active))
        self._nbr[0].extend([nb.power for _, nb in active])
        self._nbr[1].extend([nb.soc for _, nb in active])
        ep, tp, ee, te = self._widen
        for _, nb in active:
            ep.append(nb.widen_power[0])
            tp.append(nb.widen_power[1])
            ee.append(nb.widen_soc[0])
            te.append(nb.widen_soc[1])

    def run(self) -> None:
        if not self.items:
            return
        node0 = self.items[0][0]
        est = (node0.est_power, node0.est_soc)
        widening = None
        if node0.reopen and est[0].has_funnel:
            ep, tp, ee, te = self._widen
            widening = (np.array([ep, ee], dtype=float), np.array([tp, te], dtype=float))
        owner = np.array(self._owner, dtype=np.intp)
        n = len(self.items)
        nbr = np.array(self._nbr, dtype=float).reshape(2, -1)
        keep = None
        trim = getattr(node0.config, "trim_f", 0)
        if trim:
            own = np.array(self._z, dtype=float) + np.array(self._x, dtype=float)
            keep = keep_mask(own, nbr, owner, trim)
        res = integrate(
            est,
            (node0.sub_power, node0.sub_soc),
            np.array(self._t0),
            np.array(self._dt),
            np.array(self._z, dtype=float),
            np.array(self._x, dtype=float),
            nbr,
            owner,
            widening,
            keep,
            own=np.array(self._own, dtype=float) if node0.event else None,
        )
        z = res.z.tolist()
        bad = res.nonfinite.tolist()
        # per node and channel, the largest |xi| over its edges (max: order-free)
        node_max = [[0.0] * n, [0.0] * n]
        escapes: list[list[tuple[str, int, float]]] = [[] for _ in range(n)]
        if owner.size:
            starts = self._starts
            if len(starts) == n:  # every node has edges: one reduction per node's run
                largest = np.maximum(np.maximum.reduceat(res.worst, starts, axis=1), 0.0)
            else:
                largest = np.zeros((2, n))
                for ch in range(2):
                    np.maximum.at(largest[ch], owner, res.worst[ch])
            node_max = largest.tolist()
            # escapes in the order channel, then neighbour (ascending id)
            for ch, e in zip(*(a.tolist() for a in np.nonzero(res.escaped))):
                value = float(res.worst[ch, e])
                escapes[self._owner[e]].append((CHANNELS[ch], self._edges[e][0], value))
        if widening is not None and res.reopened is not None:
            # only the re-opened edges' funnels changed
            for ch, e in zip(*(a.tolist() for a in np.nonzero(res.reopened))):
                value = (float(widening[0][ch, e]), float(widening[1][ch, e]))
                nb = self._edges[e][1]
                if ch == 0:
                    nb.widen_power = value
                else:
                    nb.widen_soc = value
        for idx, (node, step) in enumerate(self.items):
            node.apply_kernel(
                step,
                (z[0][idx], z[1][idx]),
                (node_max[0][idx], node_max[1][idx]),
                escapes[idx],
                (bad[0][idx], bad[1][idx]),
            )


#: The channels of a node's two estimators, in kernel order.
CHANNELS = ("power", "soc")


__all__ = ["SyncBatch", "SyncStep"]
