"""Many BESS management nodes in one process, integrated together: :class:`NodeGroup`.

A group holds one :class:`bms_node.node.BmsNode` per node (its frame checker, liveness, funnel
and fault state stay per node, in :attr:`NodeGroup.nodes`) and takes frames for any of them:

* routing by frame id: ``Sync`` goes to every node, ``Meas`` of node i to node i, ``Est`` of
  node j to j's neighbours; every other frame is ignored; each receiving node E2E-checks the
  frame itself, as a lone node does (its own alive-counter and Sync-sequence state, its own
  drop counts); only the stateless part, decoding the bytes and verifying length and CRC, is
  done once per frame for all receivers (:class:`SharedDecode`);
* on an accepted ``Sync(k)`` every receiving node steps, and the estimator integration of all
  of them is one call of the numerical kernel (:func:`bms_node.kernel.integrate`), the set-point
  allocation one vectorised call; the answers come back in node order.

The results are those of separate BmsNodes fed the same frames, byte for byte
(tests/test_group.py): neighbour silence and rejoin, the held-Sync / early-Est rule, a reboot
(:meth:`reset` of one node) and the timer-driven :meth:`step` of real-time mode behave as in
:class:`BmsNode`, because they are BmsNode's own code.

API (everything else is internal)::

    group = NodeGroup.from_scenario(scenario)      # or NodeGroup(configs)
    group.wants(frame_id) -> bool                  # cheap pre-filter: does any node listen?
    group.on_frame(msg) -> list[can.Message]       # answers of every node, node order
    group.deliver(msg, to=None) -> {node id: answers}   # the same per node; ``to`` limits
                                                   # the receivers (a frame lost at some)
    group.step(tick, period_ms, heard=..., resume=...) -> {node id: answers}   # real time
    group.reset(node_id)                           # reboot of one node
    group.run_max_xi() -> {node id: (power, soc)}  # each node's max |xi| over the run
    group.nodes[node_id]                           # the BmsNode: drops, violations, ...
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Mapping
from typing import Any

import can
import numpy as np

from bms_node.allocation import allocate
from bms_node.batch import SyncBatch, SyncStep
from bms_node.node import BmsNode, NodeConfig, ScenarioView
from dbc.codec import Codec, Decoded, FrameChecker, get_codec
from dbc.errors import DecodeError


class SharedDecode:
    """A codec whose :meth:`decode` remembers its last results: a frame handed to several
    nodes is decoded and CRC-checked once. Decoding is a function of the frame's id, flags and
    bytes alone, which form the key; everything else is the wrapped codec's."""

    def __init__(self, codec: Codec, size: int = 256) -> None:
        self._codec = codec
        self.frame_id = codec.frame_id  # the wrapped codec's (bound here: no __getattr__ call)
        self.encode = codec.encode
        self._size = size
        self._memo: dict[tuple, Decoded | tuple[int | None, str, str]] = {}

    def __getattr__(self, name: str) -> Any:
        return getattr(self._codec, name)

    def checker(self, max_delta: int = 3) -> FrameChecker:
        return FrameChecker(self, max_delta)  # decodes through this object

    def decode(self, msg: can.Message) -> Decoded:
        key = (
            msg.arbitration_id,
            bytes(msg.data),
            msg.is_extended_id,
            msg.is_remote_frame,
            msg.is_error_frame,
            msg.is_fd,
        )
        found = self._memo.get(key)
        if found is None:
            try:
                found = self._codec.decode(msg)
            except DecodeError as exc:
                found = (exc.frame_id, exc.kind, exc.reason)
            if len(self._memo) >= self._size:
                self._memo.clear()
            self._memo[key] = found
        if isinstance(found, Decoded):
            return found
        raise DecodeError(*found)  # a DecodeError's arguments: a fresh exception per receiver


class NodeGroup:
    """The nodes of ``configs`` (in that order: the order of the answers); see the module."""

    def __init__(self, configs: Iterable[NodeConfig], codec: Codec | None = None) -> None:
        self.codec = codec or get_codec()
        #: the group's decoder (each frame decoded once for all its receivers); a simulator
        #: in the same process may check its frames through it too
        self.decoder = shared = SharedDecode(self.codec)
        self.nodes: dict[int, BmsNode] = {}
        for cfg in configs:
            if cfg.node_id in self.nodes:
                raise ValueError(f"node {cfg.node_id} is in the group twice")
            self.nodes[cfg.node_id] = BmsNode(cfg, shared)
        routes: dict[int, list[BmsNode]] = {}
        for node in self.nodes.values():
            for fid in sorted(node.frame_ids):
                routes.setdefault(fid, []).append(node)
        self._routes = {fid: tuple(nodes) for fid, nodes in routes.items()}
        self._limit_arrays: dict[tuple[int, ...], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    @classmethod
    def from_scenario(
        cls, scenario: ScenarioView, kind: str | None = None, node_ids: Iterable[int] | None = None
    ) -> NodeGroup:
        """A group of the scenario's nodes (or of ``node_ids``), estimator ``kind``."""
        ids = scenario.node_ids if node_ids is None else list(node_ids)
        return cls(NodeConfig.from_scenario(scenario, nid, kind) for nid in ids)

    # ------------------------------------------------------------------ routing
    def wants(self, frame_id: int) -> bool:
        """True if any node of the group listens to ``frame_id``."""
        return frame_id in self._routes

    def listeners(self, frame_id: int) -> list[int]:
        """Ids of the nodes that listen to ``frame_id``, in node order."""
        return [node.node_id for node in self._routes.get(frame_id, ())]

    def on_frame(self, msg: can.Message) -> list[can.Message]:
        """Hand ``msg`` to every node listening to it; the answers of all, in node order."""
        answers = self.deliver(msg)
        if not answers:
            return []
        if len(answers) == 1:
            return next(iter(answers.values()))
        return [m for frames in answers.values() for m in frames]

    def deliver(
        self, msg: can.Message, to: Collection[int] | None = None
    ) -> dict[int, list[can.Message]]:
        """Hand ``msg`` to the nodes listening to it (only those in ``to``, if given).

        Returns, in node order, the answers of each node that answered (only a Sync makes
        nodes answer).
        """
        receivers = self._routes.get(msg.arbitration_id)
        if not receivers:
            return {}
        syncs = []
        for node in receivers:
            if to is not None and node.node_id not in to:
                continue
            got = node.take(msg)
            if got is not None:
                syncs.append((node, got[0], got[1]))
        return self._step_all(syncs) if syncs else {}

    def deliver_one(self, msg: can.Message, node_id: int) -> dict[int, list[can.Message]]:
        """:meth:`deliver` with ``to={node_id}`` (a frame that reached one node's bus)."""
        node = self.nodes[node_id]
        got = node.take(msg)  # a frame the node does not listen to is not taken
        return {} if got is None else self._step_all([(node, got[0], got[1])])

    # ------------------------------------------------------------------ stepping
    def step(
        self,
        tick: int,
        period_ms: float,
        heard: Mapping[int, Iterable[int]] | None = None,
        resume: Collection[int] = (),
        to: Iterable[int] | None = None,
    ) -> dict[int, list[can.Message]]:
        """:meth:`BmsNode.step` for the nodes in ``to`` (default all) at once.

        heard   node id -> neighbours whose Est arrived since that node's last step
        resume  ids of nodes whose timer stalled (see :meth:`BmsNode.step`)
        """
        heard = heard or {}
        items = []
        for nid in self.nodes if to is None else to:
            node = self.nodes[nid]
            node.prepare_step(tick, heard.get(nid, ()), nid in resume)
            items.append((node, tick, period_ms))
        return self._step_all(items)

    def reset(self, node_id: int) -> None:
        """Boot state of one node (a reboot), as :meth:`BmsNode.reset`."""
        self.nodes[node_id].reset()

    def run_max_xi(self) -> dict[int, tuple[float, float]]:
        """Each node's largest |xi| per channel (power, soc) over every sub-step of the run,
        from its own state (:attr:`BmsNode.run_max_xi`: never reset, a reboot included)."""
        return run_max_xi(self.nodes.values())

    def _limits(self, nodes: list[BmsNode]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(a1, a2, rating) of ``nodes`` as arrays, kept per set of nodes (configs are fixed)."""
        key = tuple(n.node_id for n in nodes)
        found = self._limit_arrays.get(key)
        if found is None:
            if len(self._limit_arrays) >= 64:
                self._limit_arrays.clear()
            found = self._limit_arrays[key] = (
                np.array([n.config.a1 for n in nodes]),
                np.array([n.config.a2 for n in nodes]),
                np.array([n.config.rating for n in nodes]),
            )
        return found

    def _step_all(self, items: list[tuple[BmsNode, int, float]]) -> dict[int, list[can.Message]]:
        steps: list[tuple[BmsNode, SyncStep]] = []
        batches: dict[tuple, SyncBatch] = {}
        for node, tick, period_ms in items:
            step = node.begin_sync(tick, period_ms)
            if step is None:
                continue
            steps.append((node, step))
            if step.integrate:
                batch = batches.get(node.kernel_key)
                if batch is None:
                    batch = batches[node.kernel_key] = SyncBatch(node.kernel)
                batch.add(step)
        for batch in batches.values():
            batch.run()
        if not steps:
            return {}
        for node, step in steps:
            node.estimate(step)  # takes in its part of its batch's result
        nodes = [node for node, _ in steps]
        power = allocate(
            np.array([n.phat for n in nodes]),
            np.array([n.ehat for n in nodes]),
            np.array([n.soc for n in nodes]),
            *self._limits(nodes),
        ).tolist()
        return {node.node_id: node.end_sync(step, p) for (node, step), p in zip(steps, power)}


def run_max_xi(nodes: Iterable[BmsNode]) -> dict[int, tuple[float, float]]:
    """node id -> (max |xi| power, max |xi| soc) over the run, from each node's own state."""
    return {n.node_id: (float(n.run_max_xi[0]), float(n.run_max_xi[1])) for n in nodes}


__all__ = ["NodeGroup", "run_max_xi"]
