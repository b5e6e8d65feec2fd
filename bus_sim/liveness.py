"""Lost-node detection by the bus simulator: a node silent for ``silence_ticks`` periods is lost.

A node is heard in a tick when any of its frames (Cmd, Est, Diag or Heartbeat) arrives during it. A
node not heard for ``silence_ticks`` consecutive ticks (the scenario's ``timing.silence_ticks``,
the same rule the nodes apply to their neighbours) is declared lost at the end of the tick in
which the count is reached:

* a ``heartbeat_loss`` event goes to the MCAP ``/sim/events`` (detail: the last tick it was
  heard, the silence in ticks);
* from the next tick on the simulator treats it as a ``node_loss`` fault (the Case 3 plant
  behaviour: no Meas frames, no power, its load leaves the network) and no longer waits for its
  Cmd, so a dead node costs at most ``silence_ticks`` reply timeouts, not one per tick.

Metrics over the remaining nodes use :func:`with_detected_losses`: the detected losses become
``node_loss`` faults of the scenario, so the settled window excludes the re-convergence.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import can

from bus_sim.busmaster import BusRunResult, LockstepMaster
from bus_sim.mcap_can import iter_json
from bus_sim.runlog import EVENTS_TOPIC

HEARTBEAT_LOSS = "heartbeat_loss"


@dataclasses.dataclass
class LostNode:
    node: int
    tick: int  # tick at whose end the loss was detected
    t_h: float
    last_heard: int | None  # last tick the node was heard in (None: never)


class SilenceMonitor:
    """Per node, the last tick it was heard in; :meth:`lost` names the nodes silent too long."""

    def __init__(self, node_ids, silence_ticks: int, start_tick: int = 0) -> None:
        self.silence_ticks = max(int(silence_ticks), 1)
        self.last_heard: dict[int, int | None] = {nid: None for nid in node_ids}
        self._start = start_tick - 1  # silence is counted from the first tick
        self.declared: set[int] = set()

    def heard(self, node: int, tick: int) -> None:
        if node in self.last_heard:
            self.last_heard[node] = tick

    def silent_for(self, node: int, tick: int) -> int:
        last = self.last_heard[node]
        return tick - (self._start if last is None else last)

    def lost(self, tick: int, watched) -> list[int]:
        """Nodes of ``watched`` not yet declared whose silence reached the limit at ``tick``."""
        out = [
            nid
            for nid in watched
            if nid not in self.declared and self.silent_for(nid, tick) >= self.silence_ticks
        ]
        self.declared.update(out)
        return out


class DetectingMaster(LockstepMaster):
    """:class:`LockstepMaster` that detects lost nodes (see the module docstring).

    ``on_tick(tick)`` is called at the start of every tick's reply collection (after the tick's
    Meas and Sync are sent); the multi-process runner polls its node processes there.
    ``on_lost(LostNode)`` is called once per detected loss.
    """

    def __init__(
        self,
        scenario,
        bus: can.BusABC,
        *,
        on_tick: Callable[[int], None] | None = None,
        on_lost: Callable[[LostNode], None] | None = None,
        **kwargs,
    ) -> None:
        super().__init__(scenario, bus, **kwargs)
        self.on_tick = on_tick
        self.on_lost = on_lost
        self.monitor = SilenceMonitor(self.ids, scenario.timing.silence_ticks)
        self.lost_nodes: list[LostNode] = []
        self._node_of = {}
        for nid in self.ids:
            for kind in ("Cmd", "Est", "Diag", "Heartbeat"):
                self._node_of[self.codec.frame_id(kind, nid)] = nid

    def _collect(self, tick: int, pending: set[int], result: BusRunResult) -> list[can.Message]:
        if self.on_tick is not None:
            self.on_tick(tick)
        watched = set(pending)
        replies = super()._collect(tick, pending, result)
        for msg in replies:
            nid = self._node_of.get(msg.arbitration_id)
            if nid is not None:
                self.monitor.heard(nid, tick)
        for nid in self.monitor.lost(tick, sorted(watched)):
            t_h = tick * self.dt_h
            lost = LostNode(nid, tick, t_h, self.monitor.last_heard[nid])
            self.lost_nodes.append(lost)
            # from the next tick on: a node_loss (no Meas, no power, not waited for)
            self.dead_from[nid] = min(self.dead_from[nid], tick + 1)
            if self.log is not None:
                self.log.event(
                    t_h,
                    HEARTBEAT_LOSS,
                    nid,
                    last_heard_tick=lost.last_heard,
                    silence_ticks=self.monitor.silence_ticks,
                    t_silent_h=(0 if lost.last_heard is None else lost.last_heard + 1) * self.dt_h,
                )
            if self.on_lost is not None:
                self.on_lost(lost)
        return replies


def logged_losses(path: str) -> list[dict]:
    """The ``heartbeat_loss`` events of a run log (``t_h``, ``node``, ``detail``)."""
    return [
        record
        for _, _, record in iter_json(path, EVENTS_TOPIC)
        if record.get("kind") == HEARTBEAT_LOSS
    ]


def with_detected_losses(scenario, losses) -> object:
    """``scenario`` with each detected loss (``heartbeat_loss`` records) as a node_loss fault.

    Only for computing metrics: the settled window then excludes each re-convergence, as for a
    scripted Case 3 loss. The fault starts when the node fell silent (``t_silent_h``: the tick
    after it was last heard), not when the silence was detected.
    """
    from hil_scenarios.model import Fault

    def start(rec) -> float:
        return float(rec.get("detail", {}).get("t_silent_h", rec["t_h"]))

    extra = tuple(
        Fault(kind="node_loss", t_start_h=start(rec), node=int(rec["node"]))
        for rec in losses
        if not any(f.kind == "node_loss" and f.node == rec["node"] for f in scenario.faults)
    )
    if not extra:
        return scenario
    return dataclasses.replace(scenario, faults=tuple(scenario.faults) + extra)
