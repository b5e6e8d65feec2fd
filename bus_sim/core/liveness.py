"""Lost-node detection: a node silent for ``silence_ticks`` periods is lost.

A node is heard in a tick when any of its frames (Cmd, Est or Heartbeat) arrives during it. A
node not heard for ``silence_ticks`` consecutive ticks (the scenario's ``timing.silence_ticks``,
the same rule the nodes apply to their neighbours) is declared lost at the end of the tick in
which the count is reached, and a ``heartbeat_loss`` event goes to the MCAP ``/sim/events``
(:meth:`bus_sim.core.engine.TickEngine.heartbeat_loss`; detail: the last tick it was heard, the
silence in ticks). What the loss does to the plant is the clock's business: lockstep treats it
as a ``node_loss`` from the next tick on (no Meas, no power, no longer waited for), real time
only reports it (a stalled node is silent too; the converter holds its last set-point).

The loss is also sent on the bus: the engine's NMT master (:mod:`bus_sim.core.nmt_master`) sends
the node NMT "stop", resets it when it is heard again (stopped heartbeat) and, on its boot-up,
starts it and hands it back to the monitor (:meth:`SilenceMonitor.rejoin`): a paused node never
feeds its neighbours after it was dropped, and rejoins through boot-up.

Metrics over the remaining nodes use :func:`with_detected_losses`: the detected losses become
``node_loss`` faults of the scenario, so the settled window excludes the re-convergence.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

from bus_sim.logs.runlog import EVENTS_TOPIC
from bus_sim.mcaplog import iter_json

if TYPE_CHECKING:
    from hil_scenarios.model import Scenario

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
        self.now = start_tick  # the latest tick asked about (the monitor's clock)

    def heard(self, node: int, tick: int) -> None:
        if node in self.last_heard:
            self.last_heard[node] = tick

    def rejoin(self, node: int) -> None:
        """A lost node is back (its boot-up): watched again from the monitor's latest tick."""
        self.declared.discard(node)
        self.heard(node, self.now)

    def silent_for(self, node: int, tick: int) -> int:
        last = self.last_heard[node]
        return tick - (self._start if last is None else last)

    def lost(self, tick: int, watched) -> list[int]:
        """Nodes of ``watched`` not yet declared whose silence reached the limit at ``tick``."""
        self.now = max(self.now, tick)
        out = [
            nid
            for nid in watched
            if nid not in self.declared and self.silent_for(nid, tick) >= self.silence_ticks
        ]
        self.declared.update(out)
        return out


def logged_losses(path: str) -> list[dict]:
    """The ``heartbeat_loss`` events of a run log (``t_h``, ``node``, ``detail``)."""
    return [
        record
        for _, _, record in iter_json(path, EVENTS_TOPIC)
        if record.get("kind") == HEARTBEAT_LOSS
    ]


def logged_boot_ups(path: str) -> list[dict]:
    """The ``boot_up`` events of a run log: rejoins of lost nodes (bus_sim/core/nmt_master.py)."""
    return [
        record for _, _, record in iter_json(path, EVENTS_TOPIC) if record.get("kind") == "boot_up"
    ]


def with_detected_losses(scenario: Scenario, losses) -> Scenario:
    """``scenario`` with each detected loss (``heartbeat_loss`` records) as a node_loss fault.

    Only for computing metrics: the settled window then excludes each re-convergence, as for a
    scripted Case 3 loss. The fault starts when the node fell silent (``t_silent_h``: the tick
    after it was last heard), not when the silence was detected.
    """
    from hil_scenarios.faults import with_node_losses

    def start(rec) -> float:
        return float(rec.get("detail", {}).get("t_silent_h", rec["t_h"]))

    return with_node_losses(scenario, [(int(rec["node"]), start(rec)) for rec in losses])
