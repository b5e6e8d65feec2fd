"""One Sync's estimator work for a batch of nodes: gather, one kernel call, hand back.

A node's Sync handling has three phases (:class:`bms_node.node.BmsNode`): ``begin_sync``
(neighbour liveness and the step to integrate: a :class:`SyncStep`), the integration (a
:class:`SyncBatch`: one :func:`bms_node.kernel.integrate` call for every node of the batch),
then ``estimate`` (which takes in the step's result), the allocation and ``end_sync`` (answer
frames). A lone node runs a batch of one; :class:`bms_node.group.NodeGroup` one batch for all
its nodes of the same :class:`KernelSpec`.

The batch knows no node. What it reads and writes is public and defined here:

* :class:`KernelSpec`, what the nodes of a batch share (estimators, sub-steps, the on_escape
  and resilient rules, periodic or event-triggered Est),
* :class:`SyncStep`, one node's step: its times, its own z, held measurement and last-sent
  values, its live neighbours; :meth:`SyncBatch.run` writes the result into it (the new z,
  :attr:`SyncStep.max_xi`, :attr:`SyncStep.escapes`, :attr:`SyncStep.nonfinite`),
* :class:`NeighbourState`, what a node holds of one neighbour for the kernel: its last received
  estimates and the funnel of the edge to it, which the batch re-opens in place.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from bms_node.estimators import ConsensusEstimator
from bms_node.kernel import integrate
from bms_node.wmsr import keep_mask

#: The channels of a node's two estimators, in kernel order.
CHANNELS = ("power", "soc")


@dataclass
class NeighbourState:
    """One neighbour as a node's integration sees it: its estimates as last received (the
    values the kernel holds over the step) and the re-opened funnel of the edge to it, per
    channel ``(extra, t_open)`` (:mod:`bms_node.kernel`), which :meth:`SyncBatch.run` updates."""

    power: float = 0.0
    soc: float = 0.0
    widen_power: tuple[float, float] = (0.0, 0.0)
    widen_soc: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class KernelSpec:
    """What every node of one :class:`SyncBatch` shares: the estimators and their sub-steps per
    channel (power, soc), whether an escaped funnel is re-opened (``on_escape = "reopen"``),
    the resilient rule's trim per side (:mod:`bms_node.wmsr`, 0: off) and whether Est is
    event-triggered (the node couples on its own last-sent values)."""

    estimators: tuple[ConsensusEstimator, ConsensusEstimator]
    substeps: tuple[int, int]
    reopen: bool
    trim_f: int
    event: bool


@dataclass(slots=True)
class SyncStep:
    """One node's step at one Sync: the tick, its live neighbours (ascending id) and, if it
    integrates, its step [t0, t0 + dt] in hours and its own state per channel (power, soc): z
    at t0, the held measurement x and (event mode) the values it last sent.

    :meth:`SyncBatch.run` writes the result into it: z becomes the z at t0 + dt (kept where the
    integration was not finite); and it sets (not before) the largest |xi| over its edges, the
    edges that left the funnel as (channel, neighbour id, |xi|) in channel then neighbour order,
    and whether the integration was not finite, per channel.

    (Plain floats and shared constants, not new tuples: a step lives until its answer frames
    are made, and objects the garbage collector tracks would make it collect more often.)"""

    tick: int
    active: list[tuple[int, NeighbourState]]
    integrate: bool = False
    t0: float = 0.0
    dt: float = 0.0
    z_power: float = 0.0
    z_soc: float = 0.0
    x_power: float = 0.0
    x_soc: float = 0.0
    own: tuple[float, float] = (0.0, 0.0)
    # the rest of the result, set by SyncBatch.run
    max_xi: tuple[float, float] = field(init=False, repr=False, compare=False)
    escapes: Sequence[tuple[str, int, float]] = field(init=False, repr=False, compare=False)
    nonfinite: tuple[bool, bool] = field(init=False, repr=False, compare=False)


#: :attr:`SyncStep.nonfinite` of a step whose integration was finite on both channels.
FINITE = (False, False)


class SyncBatch:
    """Steps integrating at one Sync, gathered into one :func:`bms_node.kernel.integrate` call.

    Every step's node runs ``spec`` (:attr:`bms_node.node.BmsNode.kernel_key` equal). :meth:`add`
    each step, :meth:`run` once: the kernel integrates both channels of every step and each
    step gets its part of the result.
    """

    def __init__(self, spec: KernelSpec) -> None:
        self.spec = spec
        self.steps: list[SyncStep] = []
        self._rows: list[float] = []  # per step, 8 floats: t0, dt, z, x, own
        self._owner: list[int] = []  # per edge: the index of its step
        self._starts: list[int] = []  # first edge of each step that has edges
        self._edges: list[tuple[int, NeighbourState]] = []  # (neighbour id, its state) per edge
        self._nbr: tuple[list[float], list[float]] = ([], [])  # per edge: neighbour's power, soc
        #: escaped funnels re-open: the edges' funnels are the kernel's too
        self._reopen = spec.reopen and spec.estimators[0].has_funnel
        self._funnels: list[float] = []  # per edge, 4 floats: extra_p, t_p, extra_e, t_e

    def add(self, step: SyncStep) -> None:
        """Gather one integrating step (its node runs this batch's :attr:`spec`)."""
        idx = len(self.steps)
        self.steps.append(step)
        own = step.own
        self._rows.extend(
            (step.t0, step.dt, step.z_power, step.z_soc, step.x_power, step.x_soc, own[0], own[1])
        )
        active = step.active
        if active:
            self._starts.append(len(self._owner))  # where this step's edges begin
            self._edges.extend(active)
            self._owner.extend([idx] * len(active))
            self._nbr[0].extend([nb.power for _, nb in active])
            self._nbr[1].extend([nb.soc for _, nb in active])
            if self._reopen:
                funnels = self._funnels
                for _, nb in active:
                    funnels.extend(nb.widen_power + nb.widen_soc)

    def run(self) -> None:
        """One kernel call for every step added: each step gets its result (see
        :class:`SyncStep`), each re-opened funnel goes back to its :class:`NeighbourState`."""
        if not self.steps:
            return
        spec = self.spec
        est = spec.estimators
        n, m = len(self.steps), len(self._owner)
        # one C-ordered (8, n) array: rows t0, dt, z (2), x (2), own (2)
        rows = np.array(self._rows, dtype=float).reshape(n, 8).T.copy()
        z, x = rows[2:4], rows[4:6]
        widening = None
        if self._reopen:
            # (extra, t_open), each (channel, edge), C-ordered: the kernel updates them in place
            funnels = (
                np.array(self._funnels, dtype=float).reshape(m, 2, 2).transpose(2, 1, 0).copy()
            )
            widening = (funnels[0], funnels[1])
        owner = np.array(self._owner, dtype=np.intp)
        nbr = np.array(self._nbr, dtype=float).reshape(2, m)
        keep = None
        if spec.trim_f:
            keep = keep_mask(z + x, nbr, owner, spec.trim_f)
        res = integrate(
            est,
            spec.substeps,
            rows[0],
            rows[1],
            z,
            x,
            nbr,
            owner,
            widening,
            keep,
            own=rows[6:8] if spec.event else None,
        )
        new_z = res.z.tolist()
        bad = res.nonfinite.tolist()
        # per step and channel, the largest |xi| over its edges (max: order-free)
        node_max = [[0.0] * n, [0.0] * n]
        escapes: dict[int, list[tuple[str, int, float]]] = {}  # of the steps that have any
        if owner.size:
            starts = self._starts
            if len(starts) == n:  # every step has edges: one reduction per step's run
                largest = np.maximum(np.maximum.reduceat(res.worst, starts, axis=1), 0.0)
            else:
                largest = np.zeros((2, n))
                for ch in range(2):
                    np.maximum.at(largest[ch], owner, res.worst[ch])
            node_max = largest.tolist()
            # escapes in the order channel, then neighbour (ascending id)
            for ch, e in zip(*(a.tolist() for a in np.nonzero(res.escaped))):
                value = float(res.worst[ch, e])
                found = (CHANNELS[ch], self._edges[e][0], value)
                escapes.setdefault(self._owner[e], []).append(found)
        if widening is not None and res.reopened is not None:
            # only the re-opened edges' funnels changed
            for ch, e in zip(*(a.tolist() for a in np.nonzero(res.reopened))):
                funnel = (float(widening[0][ch, e]), float(widening[1][ch, e]))
                nb = self._edges[e][1]
                if ch == 0:
                    nb.widen_power = funnel
                else:
                    nb.widen_soc = funnel
        z_power, z_soc = new_z
        max_power, max_soc = node_max
        bad_power, bad_soc = bad
        for idx, step in enumerate(self.steps):
            step.z_power = z_power[idx]
            step.z_soc = z_soc[idx]
            step.max_xi = (max_power[idx], max_soc[idx])
            step.escapes = escapes.get(idx, ())
            b_p, b_s = bad_power[idx], bad_soc[idx]
            step.nonfinite = (b_p, b_s) if b_p or b_s else FINITE


__all__ = ["CHANNELS", "FINITE", "KernelSpec", "NeighbourState", "SyncBatch", "SyncStep"]
