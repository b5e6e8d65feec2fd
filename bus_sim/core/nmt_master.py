"""The simulator as CANopen NMT master: lost nodes are stopped, heard ones reset and restarted.

The tick engine (:class:`bus_sim.core.engine.TickEngine`) owns one :class:`NmtMaster`:

* a node declared lost (:mod:`bus_sim.core.liveness`) is sent NMT "stop remote node"
  (``[0x02, id]`` on id 0x000) when :attr:`NmtMaster.stop_lost` (node processes,
  bus_sim/runners/processes.py; in the simulator's own process a loss is a stalled thread,
  only reported): it sends nothing but its heartbeat from then on;
* a heartbeat with state *stopped* (a node stopped by us, or by itself after a Sync silence
  or a pause) is answered with "reset node" (``[0x81, id]``), at most once per
  :data:`RESET_RETRY_TICKS` ticks while the node has not booted;
* the boot-up of a node we stopped or reset is its rejoin: "start remote node" (``[0x01, id]``),
  a ``boot_up`` and a ``node_rejoin`` event, and the clock takes it back as a live node from
  the next tick (the silence monitor forgets the loss);
* a heartbeat with state *pre-operational* is answered with "start".

The NMT frames the simulator sends and the stopped / pre-operational heartbeats it hears are
logged as frames (``/can``, at the tick's start time) and counted (:attr:`NmtMaster.sent`);
every command is also an ``nmt`` event. A boot-up is not logged as a frame (as before the run,
bus_sim/core/bootup.py), only as its event. None of this happens unless a node is lost, so a
run where no node is ever lost logs exactly what it logged before.

A second sender of a node id (a second ``bess-hil node --node-id N`` started after the
boot-up wait, which refuses two senders before the run, bus_sim/core/bootup.py) announces its
boot-up while the node is live. Each node may announce itself once during the run without
being asked (an announcement sent just before the run's "start" reached it), once per
scripted ``reboot`` fault and once per "reset node" sent; a boot-up beyond that is a
``duplicate_node`` event and one line on stderr (once per node; :attr:`NmtMaster.duplicates`
counts them). The master does not stop the run for it: it cannot tell which sender is the
node of the run.

An NMT command is an unauthenticated frame: anyone on the bus can send one (README: NMT).
"""

from __future__ import annotations

import math
import sys
from collections import Counter
from typing import TYPE_CHECKING

import can

from dbc.codec import get_codec
from dbc.nmt import NmtCommand, NmtState, nmt_frame

if TYPE_CHECKING:
    from bus_sim.core.liveness import SilenceMonitor

#: Ticks before a reset is sent again to a stopped node that did not boot up.
RESET_RETRY_TICKS = 10


class NmtMaster:
    """NMT master of ``engine`` (see the module docstring)."""

    def __init__(self, engine) -> None:
        self.engine = engine
        codec = get_codec()
        self._beat = {codec.frame_id("Heartbeat", nid): nid for nid in engine.ids}
        self.monitor: SilenceMonitor | None = None  # the clock's, when it detects losses
        # stop lost nodes (node processes, which a pause can turn into ghosts); in the
        # simulator's own process a loss is a stalled thread and is only reported
        self.stop_lost = False
        self.stopped: set[int] = set()  # sent "stop", not yet booted again
        self.resetting: dict[int, int] = {}  # node -> tick its last reset was sent
        # node -> tick of its last reset, kept after its rejoin: a stopped heartbeat it sent
        # before the reset took effect (still queued) must not reset it a second time
        self.last_reset: dict[int, int] = {}
        self.sent: Counter[str] = Counter()
        self.boot_ups: list[tuple[int, int]] = []  # (node, tick) of every rejoin boot-up
        # boot-ups a node may send during the run unasked (module docstring): one late
        # announcement, one per scripted reboot; each reset sent adds one
        self._boot_allowance: Counter[int] = Counter({nid: 1 for nid in engine.ids})
        for fault in engine.scenario.faults:
            if fault.kind == "reboot" and fault.node in self._boot_allowance:
                self._boot_allowance[fault.node] += 1
        self.duplicates: dict[int, int] = {}  # node -> boot-ups beyond its allowance

    # ------------------------------------------------------------------ commands
    def send(self, cmd: NmtCommand, node: int, tick: int, reason: str) -> None:
        """Put ``cmd`` for ``node`` on the bus (past the fault layer), log and count it."""
        engine = self.engine
        msg = nmt_frame(cmd, node)
        engine.bus.bus.send(msg)
        self.sent[cmd.name.lower()] += 1
        if cmd in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION):
            self._boot_allowance[node] += 1
        if engine.log is not None:
            msg.timestamp = engine.tick_t_s
            msg.channel = engine.channel
            msg.is_rx = False
            engine.log.frame(msg, None, tick)
            engine.log.event(
                tick * engine.dt_h, "nmt", node, command=cmd.name.lower(), reason=reason
            )

    def stop(self, node: int, tick: int) -> None:
        """The node was declared lost at ``tick``: NMT stop."""
        if node in self.engine.scripted_loss or not self.stop_lost:
            return  # a scripted loss is a node without power: nobody to stop
        self.stopped.add(node)
        self.send(NmtCommand.STOP, node, tick, "lost")

    # ------------------------------------------------------------------ heard frames
    def take(self, msg: can.Message) -> bool:
        """Handle a received frame if it is a node's NMT news (boot-up, stopped or
        pre-operational heartbeat); True when it was (the clock does not see it)."""
        node = self._beat.get(msg.arbitration_id)
        if node is None or len(msg.data) != 1 or msg.is_error_frame or msg.is_remote_frame:
            return False
        state = msg.data[0]
        if state == NmtState.OPERATIONAL:
            return False
        engine = self.engine
        tick = engine.tick_now
        if state == NmtState.BOOT_UP:
            if not msg.is_extended_id:  # a 29-bit frame is not the node's heartbeat
                if self._boot_allowance[node] > 0:
                    self._boot_allowance[node] -= 1
                else:
                    self._duplicate(node, tick)
            if node in self.stopped or node in self.resetting:
                self._rejoin(node, tick)
            return True  # a late announcement from before the run: not part of it
        engine.account(msg, tick, engine.tick_t_s, True)
        if state == NmtState.STOPPED:
            last = self.last_reset.get(node)
            if last is None or tick - last >= RESET_RETRY_TICKS:
                self.resetting[node] = self.last_reset[node] = tick
                self.send(NmtCommand.RESET_NODE, node, tick, "heard stopped")
        elif state == NmtState.PRE_OPERATIONAL:
            self.send(NmtCommand.START, node, tick, "heard pre-operational")
        return True

    def _duplicate(self, node: int, tick: int) -> None:
        """A boot-up of ``node`` nobody asked for: a second sender of its id (docstring)."""
        first = node not in self.duplicates
        self.duplicates[node] = self.duplicates.get(node, 0) + 1
        if not first:
            return
        engine = self.engine
        engine.event(
            tick * engine.dt_h, "duplicate_node", node, reason="unexpected boot-up", tick=tick
        )
        print(
            f"bess-hil: warning: node {node}: a boot-up at tick {tick} while it is live: a second"
            f" sender with node id {node} on the bus (a second 'bess-hil node --node-id {node}'"
            "?); its frames mix with the node's (duplicate_node event)",
            file=sys.stderr,
        )

    def _rejoin(self, node: int, tick: int) -> None:
        engine = self.engine
        self.stopped.discard(node)
        self.resetting.pop(node, None)
        self.boot_ups.append((node, tick))
        engine.event(tick * engine.dt_h, "boot_up", node)
        self.send(NmtCommand.START, node, tick, "boot-up")
        # a live node from the next tick on: Meas again, waited for, watched for silence
        if node not in engine.scripted_loss:
            engine.dead_from[node] = math.inf
            engine.rejoined(node)
        if self.monitor is not None:
            self.monitor.rejoin(node)
        engine.event(tick * engine.dt_h, "node_rejoin", node, via="boot_up")
