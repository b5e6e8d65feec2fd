"""The lockstep clock: every tick waits for every live node's answer before the next.

Per tick k (t_k = k * period, hours), driving a :class:`bus_sim.core.engine.TickEngine`:

1. the tick's frames go out (injected frames, fault frames, ``Meas(k)`` per live node, ``Sync(k)``);
2. receive until the ``Cmd(k)`` frame of every live node is in, waiting at most
   ``reply_timeout_s`` of wall time (a node that misses it is counted in ``timeouts`` and its
   last set-point is held, as a real converter holds its last reference);
3. log the tick, apply the set-points and advance the plant by one period.

Determinism: every frame of a tick is logged in a canonical order, whatever the thread or
process scheduling: the simulator's own frames in the order it sent them, then the nodes'
frames by arbitration id (the order CAN arbitration gives frames queued at once), each node's
frames in the order it sent them. Two runs of a scenario therefore give identical logs.

Frame timestamps are simulated time, a fixed spacing, not a bus model: the i-th frame of tick k
in that order (i from 0) is stamped t_k + i * T, where T is the wire time of one classic 8-byte
data frame with an 11-bit identifier and worst-case bit stuffing at the scenario's bitrate
(:func:`bus_sim.busload.frame_bits`: 135 bits, 270 us at 500 kbit/s), whatever the frame's real
length or content (a 1-byte Heartbeat, a SecOC frame). Nothing is charged against the tick: no
arbitration wait, no error frames, and tick k + 1 starts at t_(k+1) however many frames tick k
had (a tick with more than period / T frames is stamped past t_(k+1)). Wire time, bus load and
late frames are the simulated bus's (:mod:`bus_sim.runners.simbus_lockstep` with
:class:`bus_sim.core.wireclock.WireLockstepClock`).

With ``detect`` (node processes, which may die or pause), a node silent for ``silence_ticks``
ticks is declared lost (:class:`bus_sim.core.liveness.SilenceMonitor`, a ``heartbeat_loss``
event; the answers of a node the NMT master stopped are no sign of life) and treated as a
``node_loss`` from the next tick on, so a dead node costs at most ``silence_ticks`` reply
timeouts. ``on_tick(tick)`` is called at the start of every tick's reply collection (the process
runner polls its node processes there), ``on_lost(LostNode)`` once per detected loss. With node
processes (the engine's NMT master stops lost nodes, ``stop_lost``) an answer carries its Sync's
tick (:attr:`bus_sim.core.engine.TickEngine.answer_ticks`):

* a Cmd whose alive counter is not the tick's (an answer to an older Sync, after a pause or a
  reply timeout) does not end the wait for the node: its Cmd of this tick is waited for
  :data:`STALE_GRACE_S` longer (the older one is then dropped as a stale answer, not counted as
  a timeout), so a node once late does not stay one tick behind;
* when no node is waited for (every node lost or stopped), the clock still listens: what is
  queued every tick, and in heartbeat ticks (``tick % 10 == 0``) up to the reply timeout for
  the heartbeat of every node the NMT master stopped or reset (their stopped heartbeats are
  answered with a reset, their boot-ups with "start"): a fleet stopped as a whole comes back
  (bus_sim/core/nmt_master.py, its recovery bound).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import can

from bms_node.trigger import HEARTBEAT_TICKS
from bus_sim.busload import frame_bits
from bus_sim.core.drive import drive, end_tick
from bus_sim.core.engine import TickEngine
from bus_sim.core.liveness import LostNode, SilenceMonitor
from bus_sim.core.result import BusRunResult
from bus_sim.progress import Progress

#: After a Cmd of an older tick, how long the node's Cmd of this tick is still waited for, s.
STALE_GRACE_S = 0.1


class LockstepClock:
    """Drives a :class:`TickEngine` in lockstep; see the module docstring."""

    def __init__(
        self,
        reply_timeout_s: float = 5.0,
        *,
        detect: bool = False,
        on_tick: Callable[[int], None] | None = None,
        on_lost: Callable[[LostNode], None] | None = None,
        progress: Progress | None = None,
    ) -> None:
        self.reply_timeout_s = reply_timeout_s
        self.detect = detect
        self.on_tick = on_tick
        self.on_lost = on_lost
        self.progress = progress
        self.lost_nodes: list[LostNode] = []
        self.monitor: SilenceMonitor | None = None

    def run(self, engine: TickEngine) -> BusRunResult:
        sc = engine.scenario
        if self.detect:
            self.monitor = SilenceMonitor(engine.ids, sc.timing.silence_ticks)
            engine.nmt.monitor = self.monitor  # a rejoin (boot-up) is watched again
            engine.answer_ticks = engine.nmt.stop_lost  # node processes: stale answers
        return drive(engine, self.progress, self._ticks(engine))

    def _ticks(self, engine: TickEngine) -> Iterator[float]:
        sc = engine.scenario
        frame_s = frame_bits(8) * (1.0 / sc.timing.bitrate)
        for k in range(sc.timing.n_ticks + 1):
            t_h = k * engine.dt_h
            alive = engine.begin(k, t_h)
            load = engine.loads(t_h)
            own = engine.send_tick(k, load, alive)
            pending = engine.live(alive)
            replies = self._collect(engine, k, pending)
            # canonical order: own frames as sent, then the replies by arbitration id
            # (stable: each node's own order kept)
            replies.sort(key=lambda m: m.arbitration_id)
            t_s = t_h * 3600.0
            for idx, msg in enumerate(own + replies):
                decoded = engine.account(msg, k, t_s + idx * frame_s, idx >= len(own))
                engine.command(decoded)
            engine.hold_lost(alive)
            end_tick(engine, k, t_h, load, alive)
            yield t_h

    def _collect(self, engine: TickEngine, tick: int, pending: set[int]) -> list[can.Message]:
        """Receive until every pending node's Cmd arrived (or the wall-time deadline)."""
        if self.on_tick is not None:
            self.on_tick(tick)
        watched = sorted(pending)
        replies: list[can.Message] = []
        deadline = time.monotonic() + self.reply_timeout_s
        cmd_ids = engine.cmd_ids
        ticked = engine.answer_ticks  # node processes: a Cmd carries its Sync's tick
        graced: dict[int, float] = {}  # node -> until when, after an older Cmd of it
        while pending:
            now = time.monotonic()
            for late in [n for n, until in graced.items() if now >= until]:
                pending.discard(late)  # (its older Cmd answered the wait, as before)
                del graced[late]
            if not pending:
                break
            remaining = deadline - now
            if remaining <= 0:
                engine.result.timeouts += len(pending) - len(graced)
                break
            wait = min(remaining, min(graced.values()) - now) if graced else remaining
            msg = engine.recv(max(wait, 0.0))
            if msg is None:
                continue
            replies.append(msg)
            nid = cmd_ids.get(msg.arbitration_id)
            if nid is None or nid not in pending:
                continue
            if ticked and (len(msg.data) < 2 or msg.data[1] & 0xF != tick & 0xF):
                graced.setdefault(nid, time.monotonic() + STALE_GRACE_S)
            else:
                pending.discard(nid)
                graced.pop(nid, None)
        if self.monitor is not None and not watched and engine.nmt.stop_lost:
            replies += self._listen_stopped(engine, tick)
        if self.monitor is not None:
            self._detect(self.monitor, engine, tick, replies, watched)
        return replies

    def _listen_stopped(self, engine: TickEngine, tick: int) -> list[can.Message]:
        """No node is waited for: take what is queued and, in a heartbeat tick, wait up to the
        reply timeout until every node the NMT master stopped or reset was heard (its stopped
        heartbeat or its boot-up, taken by the master; module docstring)."""
        nmt = engine.nmt
        awaited = nmt.awaiting()
        if not awaited:
            return []  # scripted losses only: nobody to hear
        due = tick % HEARTBEAT_TICKS == 0
        deadline = time.monotonic() + (self.reply_timeout_s if due else 0.0)
        out: list[can.Message] = []
        while True:
            news = nmt.news
            if due and all(nmt.heard_at.get(n, -1) >= tick for n in awaited):
                deadline = 0.0  # every one heard: what is queued, then the next tick
            msg = engine.recv(max(deadline - time.monotonic(), 0.0))
            if msg is not None:
                out.append(msg)
            elif nmt.news == news:
                return out  # nothing came within the time left

    def _detect(
        self,
        monitor: SilenceMonitor,
        engine: TickEngine,
        tick: int,
        replies: list[can.Message],
        watched: list[int],
    ) -> None:
        for msg in replies:
            nid = engine.node_of.get(msg.arbitration_id)
            if nid is not None and not engine.stale_at_receipt(msg):
                monitor.heard(nid, tick)
        for nid in monitor.lost(tick, watched):
            lost = LostNode(nid, tick, tick * engine.dt_h, monitor.last_heard[nid])
            self.lost_nodes.append(lost)
            # from the next tick on: a node_loss (no Meas, no power, not waited for)
            engine.dead_from[nid] = min(engine.dead_from[nid], tick + 1)
            engine.heartbeat_loss(lost, monitor.silence_ticks)
            if self.on_lost is not None:
                self.on_lost(lost)
