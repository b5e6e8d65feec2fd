"""The simulator as CANopen NMT master (CiA 302-2): lost nodes are stopped, stopped ones reset
and restarted, the end of the run announced.

The start-up (reset communication to every node, the boot-ups and pre-operational heartbeats
before the first tick, "start" to every node) is the boot-up wait's (bus_sim/core/bootup.py).
During the run the tick engine (:class:`bus_sim.core.engine.TickEngine`) owns one
:class:`NmtMaster`:

* a node declared lost (:mod:`bus_sim.core.liveness`) is sent NMT "stop remote node"
  (``[0x02, id]`` on id 0x000) when :attr:`NmtMaster.stop_lost` (the nodes are processes of
  their own: ``run --processes``, ``sim``; in the simulator's own process a loss is a stalled
  thread, only reported): it sends nothing but its heartbeat from then on, and what it still
  sends of the answers it computed before (answers to stale Syncs) is dropped and counted
  (``stale_answer``, :meth:`bus_sim.core.engine.TickEngine.account`);
* a heartbeat with state *stopped* (a node stopped by us, by itself after a Sync silence or a
  pause, or by anyone else: NMT has no authentication) is answered with "reset node"
  (``[0x81, id]``) at once, unless a reset is outstanding (sent, and the node has not booted
  since: the heartbeat may be one it sent before the reset reached it), then at most once per
  :data:`RESET_RETRY_TICKS` ticks;
* the boot-up of a node we stopped or reset is its rejoin: "start remote node" (``[0x01, id]``),
  a ``boot_up`` and a ``node_rejoin`` event, and the clock takes it back as a live node from
  the next tick (the silence monitor forgets the loss);
* a heartbeat with state *pre-operational* is answered with "start", except in tick 0: there
  it is the tail of a node's start-up, sent before the run's "start" reached it (it arrives
  before the node's first answer), neither logged nor answered;
* at the end of the run (:meth:`NmtMaster.end_run`, node processes only) ``RunEnd``
  (:data:`dbc.layout.RUN_END`: the last tick, the reason) goes out once, after the last tick's
  frames were logged, and is not logged: the node processes exit on it.

**Recovery bound.** A node stopped at tick k by anyone sends its stopped heartbeat at once and
then in every heartbeat tick (``tick % 10 == 0``) of the Syncs it receives; the master hears
it even when every node is stopped (the lockstep clock then listens for the stopped nodes'
heartbeats in heartbeat ticks, bus_sim/core/lockstep.py). So the reset goes out in tick k, or,
when a reset of ours was outstanding, in the first heartbeat tick at least
:data:`RESET_RETRY_TICKS` ticks after it: by tick k + 20. The node boots at once (self-starting:
"reset node" of a node started once), is started on its boot-up and answers from the next tick
its Meas reaches it: every node stopped at tick k sends Cmd again by tick k + 22 (one tick
after the reset when no reset was outstanding). In wall time, lockstep: the ticks before it is
declared lost cost a reply timeout each (``silence_ticks`` of them), the others the time the
live nodes take, and each heartbeat tick with every node stopped at most a reply timeout;
real time: 22 periods.

The NMT frames the simulator sends and the stopped / pre-operational heartbeats it hears are
logged as frames (``/can``, at the tick's start time) and counted (:attr:`NmtMaster.sent`);
every command is also an ``nmt`` event. A boot-up is not logged as a frame (as before the run,
bus_sim/core/bootup.py), only as its event. None of this happens unless a node is stopped or
lost, so a run where no node ever is logs exactly what it logged before.

A second sender of a node id (a second ``bess-hil node --node-id N`` started after the
boot-up wait, which refuses two senders before the run, bus_sim/core/bootup.py) announces its
boot-up while the node is live. Each node may announce itself once during the run without
being asked (an announcement sent just before the run's "start" reached it), once per
scripted ``reboot`` fault and once per "reset node" sent; a boot-up beyond that is a
``duplicate_node`` event and one line on stderr (once per node; :attr:`NmtMaster.duplicates`
counts them). The master does not stop the run for it: it cannot tell which sender is the
node of the run. (A second stock sender also sends pre-operational heartbeats, which are
answered with "start" like any node's: it then answers beside the node.)

An NMT command is an unauthenticated frame: anyone on the bus can send one (README: NMT).
"""

from __future__ import annotations

import math
import sys
from collections import Counter
from typing import TYPE_CHECKING

import can

from bus_sim.core.bootup import run_end_frame
from dbc.codec import get_codec
from dbc.nmt import NmtCommand, NmtState, nmt_frame

if TYPE_CHECKING:
    from bus_sim.core.liveness import SilenceMonitor

#: Ticks before a reset is sent again to a stopped node that did not boot up since the last.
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
        # node -> tick of its outstanding reset (sent, the node has not booted since): a
        # stopped heartbeat it sent before the reset took effect (still queued) must not reset
        # it a second time; its boot-up clears it (a frame sent after it is newer news)
        self.last_reset: dict[int, int] = {}
        self.heard_at: dict[int, int] = {}  # node -> tick its last NMT news (heartbeat) came
        self.news = 0  # heartbeats and boot-ups taken (the clock sees none of them)
        self.ended: tuple[int, int] | None = None  # (tick, reason) of the RunEnd sent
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
        # past the fault layer; authenticated when a SecOC profile is on (core/secured.py)
        wire = msg if engine.security is None else engine.security.protect_control(msg)
        if wire is not None:
            engine.bus.bus.send(wire)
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

    def awaiting(self) -> list[int]:
        """Nodes stopped or reset by the master that have not booted since (they send their
        stopped heartbeat in heartbeat ticks, and their boot-up once reset)."""
        out = (self.stopped | set(self.resetting)) - self.engine.scripted_loss
        return sorted(out)

    def end_run(self, tick: int, reason: int) -> bool:
        """The end of the run (``RunEnd``: the last tick started, the reason), once, to node
        processes only (:attr:`stop_lost`): past the fault layer, authenticated when a SecOC
        profile is on, never logged. False when it was not sent (not node processes, sent
        before, or the bus is closed)."""
        engine = self.engine
        if not self.stop_lost or self.ended is not None:
            return False
        self.ended = (tick, reason)
        msg = run_end_frame(tick, reason)
        security = getattr(engine, "security", None)
        wire = msg if security is None else security.protect_control(msg)
        if wire is None:
            return False
        try:
            engine.bus.bus.send(wire)
        except (OSError, can.CanError, ValueError):
            return False
        return True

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
        self.heard_at[node] = tick
        self.news += 1
        if state == NmtState.BOOT_UP:
            if not msg.is_extended_id:  # a 29-bit frame is not the node's heartbeat
                if self._boot_allowance[node] > 0:
                    self._boot_allowance[node] -= 1
                else:
                    self._duplicate(node, tick)
            if node in self.stopped or node in self.resetting:
                self._rejoin(node, tick)
            return True  # a late announcement from before the run: not part of it
        if state == NmtState.PRE_OPERATIONAL and tick == 0 and not msg.is_extended_id:
            return True  # the tail of its start-up: sent before the run's "start" reached it
        engine.account(msg, tick, engine.tick_t_s, True)
        if state == NmtState.STOPPED:
            last = self.last_reset.get(node) if node in self.resetting else None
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
        self.last_reset.pop(node, None)  # booted: a stopped heartbeat from now on is news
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
