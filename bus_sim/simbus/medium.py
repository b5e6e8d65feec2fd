"""The wire of one simulated CAN channel: arbitration, wire time, delivery, error handling.

A :class:`Medium` is shared by the :class:`~bus_sim.simbus.SimBus` instances (controllers)
on one channel; it sees each of them through its :class:`~bus_sim.simbus.port.Port` (the
controller's counters, its delivery sink and its transmit state, which the medium owns).
Frames that buses ``send()`` are *offered*; the medium transmits them one at a time, the
lowest :func:`~bus_sim.simbus.arbitration.arbitration_key` first among those offered when
the wire becomes free, each for its wire time at the bitrate
(:mod:`bus_sim.simbus.bitcount`). A frame is delivered (queued or handed to the listener of
each receiving bus) when it has left the wire, with the end of its EOF as ``timestamp``; the
3-bit interframe space that follows keeps the wire busy (it counts in the load) but is not
part of the frame's travel time.

Clocks (``clock=``):

- ``"lockstep"``: nothing is transmitted until a driver calls :meth:`Medium.run_until`;
  that call is a *slot* (a tick's wire budget, from the previous call's time to ``t_s``):
  frames offered before or during it get its end as deadline; the medium transmits pending
  frames while the wire becomes free before ``t_s``. A frame that starts before ``t_s`` but
  whose EOF ends after it stays *in flight* and is delivered by a later call; frames that could not
  start stay pending and go out later, in priority order, against newly offered ones. Both
  arrive *late*: lateness = end of EOF - end of their slot.
- ``"sim"`` (free-running, simulated clock): every ``send()`` is transmitted at once, in the
  sender's thread; the clock starts at ``start_s`` and advances by the wire time of each
  frame (back to back, in send order); :meth:`run_until` may insert idle time.
- ``"wall"`` (real time, wall clock): a thread of the medium
  (:class:`~bus_sim.simbus.wallclock.WallDriver`, started at the first ``send()``, stopped
  when the last bus leaves) puts the frames on the wire and delivers each when its last bit
  has left it on the wall clock. A frame starts no earlier than the moment the thread looks
  at an idle wire; while the wire is busy, the frames offered meanwhile wait and the lowest
  identifier among them goes next, back to back (the wire's timeline does not slip by the
  thread's wake-up delay; a delivery may). Timestamps are epoch seconds (``time.time()``)
  like python-can's: the end of the frame's EOF. :meth:`set_schedule` gives the run's ticks
  on the wall clock: a frame is late when it leaves more than a tick after it was offered,
  and the load is recorded per window of wall time (``stats.slots``, one per second). A
  controller has one transmit buffer per identifier: a newer frame of an identifier that is
  still waiting replaces it (counted in :attr:`replaced`), as a CANopen PDO's buffer.

A listener's ``send()`` during delivery is offered at the delivery time and competes in the
arbitration for the next frame on the wire (same slot in lockstep; in free-running mode it
is transmitted after the current delivery finishes, not nested inside it).

Thread safety: one re-entrant lock per medium; ``send()`` may be called from any thread.
Listeners run with the lock held and must not block on other threads that send. In
lockstep, a frame a thread sends after :meth:`run_until` returned (e.g. a node thread
answering a frame it got by ``recv()``) belongs to the next slot; only listeners answer
within the slot. Free-running timestamps follow the order in which threads get the lock.
"""

from __future__ import annotations

import heapq
import itertools
import math
import threading
import time
from collections.abc import Callable
from typing import Literal

from can import Message

from dbc.errors import BessHilError

from .arbitration import arbitration_key
from .bitcount import ERROR_FRAME_BITS, IFS_BITS, BitCache
from .controller import RECOVERY_SEQUENCES, ErrorState
from .faults import Corrupt, ErrorRate
from .port import Port
from .routes import RouteTable
from .stats import ChannelStats, SlotStats
from .wallclock import WallDriver

Clock = Literal["lockstep", "sim", "wall"]
CLOCKS: tuple[str, ...] = ("lockstep", "sim", "wall")
#: Recessive bits that end a frame and the next interframe space (ACK delimiter, EOF, IFS).
_RECESSIVE_RUN = 11
#: Bits of EOF + IFS, not on the wire when an error frame replaces them.
_EOF_IFS = 10


class MediumError(BessHilError, ValueError):
    """A medium that cannot be set up or driven (bad bitrate, clock, time going back)."""


class _Frame:
    """A frame offered to the medium: its snapshot, sender's port and wire bits."""

    __slots__ = ("msg", "port", "key", "seq", "deadline", "attempts", "nominal", "data")

    def __init__(self, msg: Message, port: Port, key: int, seq: int, bits: tuple[int, int]):
        self.msg = msg
        self.port = port
        self.key = key
        self.seq = seq
        self.deadline: float | None = None
        self.attempts = 1
        self.nominal, self.data = bits


def _content(f: _Frame) -> tuple:
    m = f.msg
    return (m.dlc, bytes(m.data), m.is_fd, m.bitrate_switch)


class Medium:
    """One simulated CAN channel. See the module docstring for clocks and slots.

    ``bitrate`` and ``data_bitrate`` (CAN FD data phase) in bit/s; ``start_s`` the initial
    simulated time (ignored by ``clock="wall"``).
    """

    def __init__(
        self,
        channel: str | int = "simbus",
        *,
        bitrate: int = 500_000,
        data_bitrate: int = 2_000_000,
        clock: Clock = "lockstep",
        start_s: float = 0.0,
    ) -> None:
        if clock not in CLOCKS:
            raise MediumError(f"clock must be one of {', '.join(CLOCKS)}, not {clock!r}")
        for name, value in (("bitrate", bitrate), ("data_bitrate", data_bitrate)):
            if not isinstance(value, int) or value <= 0:
                raise MediumError(f"{name} must be a positive integer (bit/s), not {value!r}")
        if not math.isfinite(start_s):
            raise MediumError(f"start_s must be finite, not {start_s}")
        self.channel = channel
        self.bitrate = bitrate
        self.data_bitrate = data_bitrate
        self.clock = clock
        self._tbit = 1.0 / bitrate
        self._tbit_data = 1.0 / data_bitrate
        self._lockstep = clock == "lockstep"
        self._wall = clock == "wall"
        self._lock = threading.RLock()
        self._wake = threading.Condition(self._lock)  # wall clock: a frame for an idle wire
        self._driver: WallDriver | None = None  # the running one
        #: Wall clock: the medium's delivery thread, the last one started (its cost figures).
        self.driver: WallDriver | None = None
        self._schedule: tuple[float, float] | None = None  # wall clock: (origin_s, tick_s)
        # wall clock: the frame waiting for the wire per (port, arbitration key), one transmit
        # buffer per message: a newer frame of the same identifier replaces it
        self._buffers: dict[tuple[Port, int], _Frame] = {}
        #: Wall clock: frames replaced in their transmit buffer before they went out.
        self.replaced = 0
        self._ports: list[Port] = []
        self._routes = RouteTable(self._ports)
        self._heap: list[tuple[int, int, _Frame]] = []
        self._seq = itertools.count()
        self._bit_cache = BitCache()
        self._faults: list[Callable[[Message], bool]] = []
        self._now = time.time() if self._wall else float(start_s)
        self._wire_free = self._now  # wire idle (and idle time accounted) from here
        self._flight: tuple | None = None  # a frame still on the wire at a slot's end
        self._draining = False
        self._running = False
        # sequences of 11 recessive bits seen so far: one per frame end, idle bits / 11
        self._recessive = 0.0
        self._bus_off: list[Port] = []
        self._rec_nonzero: set = set()  # controllers whose REC > 0
        self._undated: list[_Frame] = []  # lockstep frames offered outside run_until
        self._deadline: float | None = None
        self._slot_start = self._now
        self._slot_busy = 0.0
        self._slot_frames = 0
        self._slot_late = 0
        self._carry_busy = 0.0
        #: Live statistics of this channel.
        self.stats = ChannelStats(channel, bitrate, data_bitrate)
        #: Wire time (s) of the last frame offered, as :meth:`wire_time` gives it (for the
        #: thread that offered it; each port also adds it up in its ``offered_s``).
        self.last_offer_s = 0.0
        #: Called as ``on_delivered(msg)``, lock held, once every receiver of a frame got it
        #: (before the next arbitration): a host of controllers in other processes
        #: (:mod:`bus_sim.simnet`) waits there, in lockstep, for their answers to it, which
        #: then join the same slot as a listener's would.
        self.on_delivered: Callable[[Message], None] | None = None

    # ------------------------------------------------------------------ properties
    @property
    def now(self) -> float:
        """Simulated time (s): the end of the last slot or of the last frame's EOF."""
        return self._now

    @property
    def pending(self) -> int:
        """Frames offered and not yet delivered (incl. one in flight)."""
        with self._lock:
            n = len(self._heap) + sum(len(p.txq) for p in self._ports)
            if self._flight is not None:
                n += len(self._flight[0]) + len(self._flight[1])
            return n

    @property
    def in_flight_until(self) -> float | None:
        """When the frame on the wire (if any) leaves it: the end of its EOF, s."""
        flight = self._flight
        return None if flight is None else flight[4]

    @property
    def queued(self) -> int:
        """Frames waiting for arbitration (not counting FIFO-held ones or one in flight)."""
        return len(self._heap)

    @property
    def buses(self) -> tuple:
        """The buses attached, in the order they joined (the owners of their ports)."""
        return tuple(p.owner for p in self._ports)

    def wire_time(self, msg: Message) -> float:
        """Seconds the frame ``msg`` occupies the wire, EOF and IFS included."""
        nominal, data = self._bit_cache.bits(msg)
        return nominal * self._tbit + data * self._tbit_data

    def __repr__(self) -> str:
        return (
            f"Medium({self.channel!r}, bitrate={self.bitrate}, clock={self.clock!r}, "
            f"buses={len(self._ports)})"
        )

    # ------------------------------------------------------------------ faults
    def corrupt(self, predicate: Callable[[Message], bool], times: int | None = None) -> Corrupt:
        """Destroy transmission attempts of frames matching ``predicate`` (``times``: at most)."""
        return self.add_fault(Corrupt(predicate, times))

    def error_rate(
        self, p: float, seed: int = 0, predicate: Callable[[Message], bool] | None = None
    ) -> ErrorRate:
        """Destroy each attempt with probability ``p`` (seeded; ``predicate`` narrows it)."""
        return self.add_fault(ErrorRate(p, seed, predicate))

    def add_fault(self, fault):
        """Add a wire fault ``fault(msg) -> bool`` (see :mod:`bus_sim.simbus.faults`)."""
        with self._lock:
            self._faults.append(fault)
        return fault

    def clear_faults(self) -> None:
        with self._lock:
            self._faults.clear()

    # ------------------------------------------------------------------ controllers
    def attach(self, port: Port) -> None:
        """Connect a bus's controller through its ``port`` (called by :class:`SimBus`)."""
        with self._lock:
            self._ports.append(port)
            self.stats.controllers.append(port.ctrl)
            self._invalidate_routes()

    def detach(self, port: Port) -> int:
        """Disconnect a port, dropping its pending frames; returns the ports left."""
        with self._lock:
            if port in self._ports:
                self._drop_pending(port)
                self._ports.remove(port)
                if port in self._bus_off:
                    self._bus_off.remove(port)
                self._rec_nonzero.discard(port.ctrl)
                port.ctrl.attached = False
                self._invalidate_routes()
            left = len(self._ports)
            driver = self._driver if left == 0 else None
            self._driver = None if driver is not None else self._driver
        if driver is not None:
            driver.stop()  # outside the lock: the thread takes it to finish
        return left

    def _invalidate_routes(self) -> None:
        self._routes.invalidate()

    def filters_changed(self) -> None:
        with self._lock:
            self._invalidate_routes()

    def restart(self, port: Port) -> None:
        """Host restart of a controller: error-active with TEC = REC = 0 at once."""
        with self._lock:
            if port in self._bus_off:
                self._bus_off.remove(port)
            port.ctrl.restart()
            self._rec_nonzero.discard(port.ctrl)
            self._invalidate_routes()

    def pending_of(self, bus: object) -> list[Message]:
        """The frames of ``bus`` (a bus on this medium or its port) not yet on the wire
        (waiting for arbitration or FIFO-held)."""
        with self._lock:
            port = bus if isinstance(bus, Port) else self._port_of(bus)
            if port is None:
                return []
            return [e[2].msg for e in self._heap if e[2].port is port] + [f.msg for f in port.txq]

    def _port_of(self, bus: object) -> Port | None:
        for port in self._ports:
            if port.owner is bus:
                return port
        return None

    def flush(self, port: Port) -> None:
        """Discard the port's frames not yet on the wire."""
        with self._lock:
            self._drop_pending(port, count=False)

    def _drop_pending(self, port: Port, count: bool = True) -> None:
        if self._buffers:
            self._buffers = {k: f for k, f in self._buffers.items() if k[0] is not port}
        kept = [e for e in self._heap if e[2].port is not port]
        dropped = len(self._heap) - len(kept) + len(port.txq)
        if dropped:
            heapq.heapify(kept)
            self._heap = kept
            port.txq.clear()
            if count:
                port.ctrl.dropped += dropped
                self.stats.dropped += dropped
        port.fifo_busy = False

    # ------------------------------------------------------------------ offering
    def offer(self, port: Port, msg: Message) -> None:
        """Queue ``msg`` from ``port`` for transmission (a snapshot; the caller keeps ``msg``).

        Its wire time counts in :attr:`last_offer_s` and the port's ``offered_s`` even when
        the controller is bus-off (the frame was offered)."""
        snap = Message(
            arbitration_id=msg.arbitration_id,
            is_extended_id=msg.is_extended_id,
            is_remote_frame=msg.is_remote_frame,
            channel=self.channel,
            dlc=msg.dlc,
            data=bytearray(msg.data),
            is_fd=msg.is_fd,
            bitrate_switch=msg.bitrate_switch,
            error_state_indicator=msg.error_state_indicator,
        )
        with self._lock:
            bits = self._bit_cache.bits(snap)
            wire_s = bits[0] * self._tbit + bits[1] * self._tbit_data  # as wire_time()
            self.last_offer_s = wire_s
            port.offered_s += wire_s
            ctrl = port.ctrl
            if ctrl.bus_off:
                ctrl.dropped += 1
                self.stats.dropped += 1
                return
            key = arbitration_key(snap.arbitration_id, snap.is_extended_id, snap.is_remote_frame)
            f = _Frame(snap, port, key, next(self._seq), bits)
            if self._lockstep:
                if self._running:
                    f.deadline = self._deadline
                else:
                    self._undated.append(f)
            elif self._schedule is not None:
                f.deadline = time.time() + self._schedule[1]
            if self._wall and not port.tx_fifo:
                old = self._buffers.get((port, key))
                if old is not None:  # still waiting: the buffer takes the newer frame
                    old.msg, (old.nominal, old.data), old.deadline = snap, bits, f.deadline
                    self.replaced += 1
                    return
                self._buffers[(port, key)] = f
            if port.tx_fifo:
                if port.fifo_busy:
                    port.txq.append(f)
                else:
                    port.fifo_busy = True
                    heapq.heappush(self._heap, (key, f.seq, f))
            else:
                heapq.heappush(self._heap, (key, f.seq, f))
            if self._wall:
                if self._driver is None:
                    self._driver = self.driver = WallDriver(self, self._wake)
                    if self._schedule is not None:
                        self._driver.restart_windows(self._schedule[0])
                    self._driver.start()
                elif self._flight is None:
                    self._wake.notify()  # an idle wire: the driver looks now
            elif not self._lockstep and not self._draining:
                self._drain()

    def _fifo_next(self, port: Port) -> None:
        if port.txq:
            f = port.txq.popleft()
            heapq.heappush(self._heap, (f.key, f.seq, f))
        else:
            port.fifo_busy = False

    def _drain(self) -> None:
        self._draining = True
        try:
            while self._transmit(math.inf):
                pass
        finally:
            self._draining = False

    # ------------------------------------------------------------------ lockstep driver
    def run_until(self, t_s: float) -> SlotStats:
        """Advance simulated time to ``t_s``: one slot of the wire (see the module docstring).

        Returns the slot's statistics (also appended to ``stats.slots`` in lockstep).
        """
        with self._lock:
            if self._wall:
                raise MediumError("run_until: a wall-clock medium is not driven")
            if self._running or self._draining:
                raise MediumError("run_until: called from inside a delivery")
            if not t_s >= self._now:
                raise MediumError(f"run_until: time must not go back ({t_s} < {self._now})")
            start = self._now
            self._deadline = t_s
            for f in self._undated:
                f.deadline = t_s
            self._undated.clear()
            self._slot_start = start
            carried = min(self._carry_busy, t_s - start)
            self._carry_busy -= carried
            self._slot_busy = carried
            self._slot_frames = 0
            self._slot_late = 0
            self._running = True
            try:
                flight = self._flight
                if flight is None or flight[4] <= t_s:
                    if flight is not None:
                        self._finish(flight)
                    while self._transmit(t_s):
                        pass
            finally:
                self._running = False
            if self._wire_free < t_s:
                self._idle(t_s - self._wire_free)
                self._wire_free = t_s
            self._now = t_s
            slot = SlotStats(
                start, t_s, self._slot_busy, self._slot_frames, self._slot_late, self.pending
            )
            if self._lockstep:
                self.stats.record_slot(slot)
            return slot

    def run_for(self, dt_s: float) -> SlotStats:
        """:meth:`run_until` ``now + dt_s``."""
        return self.run_until(self._now + dt_s)

    # ------------------------------------------------------------------ wall-clock driver
    def set_schedule(self, origin_s: float, tick_s: float) -> None:
        """Wall clock: the run's ticks start at ``origin_s`` (epoch s) and last ``tick_s``; a
        frame offered from now on is late when it leaves the wire more than a tick after it
        was offered (as a lockstep frame offered at its slot's start that leaves after the
        slot's end). The load windows (:class:`~bus_sim.simbus.wallclock.WallDriver`)
        restart at ``origin_s``."""
        if not self._wall:
            raise MediumError("set_schedule: only a wall-clock medium follows the wall clock")
        if not (math.isfinite(origin_s) and math.isfinite(tick_s) and tick_s > 0):
            raise MediumError(f"set_schedule: tick_s must be positive, not {tick_s}")
        with self._lock:
            self._schedule = (origin_s, tick_s)
            if self._driver is not None:
                self._driver.restart_windows(origin_s)

    def wall_step(self, now: float) -> float | None:
        """The wall clock's driver, lock held, at wall time ``now`` (epoch s): deliver the
        frame on the wire if its EOF has ended, put the next one on it (back to back when
        frames waited for the wire, else no earlier than ``now``). Returns when the frame on
        the wire leaves it (epoch s), None when the wire is idle."""
        flight = self._flight
        busy = False
        if flight is not None:
            if flight[4] > now:
                return flight[4]
            self._finish(flight)
            busy = True
        if not busy and now > self._now:
            self._now = now  # an idle wire: the next frame starts when the driver looks
        if self._heap:  # on the wire, delivered by a later step (maybe at once, when behind)
            self._transmit(math.inf, deliver_by=-math.inf)
        return self.in_flight_until

    def timeline(self, now: float) -> float:
        """Wall clock: how far the wire's own time has got at wall time ``now`` (s): ``now``,
        or the end of the last frame while the driver is behind with frames waiting."""
        if self._flight is None and not self._heap:
            return now
        return min(now, self._wire_free)

    def busy_until(self, t_s: float) -> float:
        """Wire busy time (s) up to ``t_s``: ``stats.busy_s`` without what the frame on the
        wire occupies after ``t_s``."""
        return self.stats.busy_s - max(0.0, self._wire_free - t_s)

    def overdue(self, t_s: float) -> int:
        """Frames waiting for the wire that are late by ``t_s`` (wall clock: offered more than
        a tick before)."""
        late = [e[2] for e in self._heap]
        for p in self._ports:
            late.extend(p.txq)
        return sum(1 for f in late if f.deadline is not None and f.deadline <= t_s)

    # ------------------------------------------------------------------ the wire
    def _idle(self, gap_s: float) -> None:
        self._recessive += gap_s * self.bitrate / _RECESSIVE_RUN
        if self._bus_off:
            self._recover()

    def _recover(self) -> None:
        for port in list(self._bus_off):
            ctrl = port.ctrl
            if (
                ctrl.auto_recover
                and self._recessive - ctrl.recovery_mark >= RECOVERY_SEQUENCES - 1e-9
            ):
                self._bus_off.remove(port)
                ctrl.restart()
                self._invalidate_routes()

    def _collect(self, f: _Frame) -> list[_Frame]:
        """Frames of other controllers with ``f``'s arbitration key (a collision group)."""
        heap = self._heap
        same = []
        while heap and heap[0][0] == f.key:
            same.append(heapq.heappop(heap))
        group = [f]
        seen = {f.port}
        for entry in same:
            g = entry[2]
            if g.port in seen:
                heapq.heappush(heap, entry)  # the same controller's next frame: not a collision
            else:
                seen.add(g.port)
                group.append(g)
        return group

    def _transmit(self, t_end: float, deliver_by: float | None = None) -> bool:
        """Put the next frame on the wire if it starts before ``t_end``; deliver it if it ends
        by ``t_end`` (``deliver_by``, when given). False when nothing (more) goes on the wire
        before ``t_end`` or the frame is left in flight."""
        heap = self._heap
        if not heap:
            return False
        start = self._wire_free
        now = self._now
        if now > start:
            self._idle(now - start)
            start = self._wire_free = now
        if start >= t_end:
            return False
        f = heapq.heappop(heap)[2]
        group = self._collect(f) if heap and heap[0][0] == f.key else None
        if group is not None and len(group) == 1:
            group = None  # the same controller's next frame: no collision
        if self._buffers:
            for g in group or (f,):
                if self._buffers.get((g.port, g.key)) is g:
                    del self._buffers[(g.port, g.key)]
        destroyed = False
        for fault in self._faults:
            if fault(f.msg):
                destroyed = True
                break
        winners: list[_Frame] = [f]
        failed: list[_Frame] = []
        if group is not None:
            self.stats.collisions += 1
            contents = [_content(g) for g in group]
            best = min(contents)
            winners = [g for g, c in zip(group, contents) if c == best]
            losers = [g for g, c in zip(group, contents) if c != best]
            if any(g.port.ctrl.state is ErrorState.ERROR_ACTIVE for g in losers):
                destroyed = True  # an error-active loser's bit error flags the frame
            if destroyed:
                failed, winners = group, []
            else:
                failed = losers  # error-passive losers: recessive flags, the winner goes through
            f = group[0]
        elif destroyed:
            failed, winners = [f], []
        if destroyed:
            bits_n = f.nominal - _EOF_IFS + ERROR_FRAME_BITS
        else:
            bits_n = f.nominal
        end = start + bits_n * self._tbit + f.data * self._tbit_data
        self._wire_free = end
        self._busy(start, end)
        left = end - IFS_BITS * self._tbit  # end of EOF (of the error delimiter)
        flight = (winners, failed, destroyed, start, left)
        if left > (t_end if deliver_by is None else deliver_by):
            self._flight = flight
            return False
        self._finish(flight)
        return True

    def _busy(self, start: float, end: float) -> None:
        self.stats.busy_s += end - start
        if self._lockstep and self._deadline is not None:
            slot_end = self._deadline
            inside = min(end, slot_end) - max(start, self._slot_start)
            if inside > 0:
                self._slot_busy += inside
            if end > slot_end:
                self._carry_busy += end - max(start, slot_end)

    def _finish(self, flight: tuple) -> None:
        winners, failed, destroyed, _start, end = flight
        self._flight = None
        if end > self._now:
            self._now = end
        self._recessive += 1
        stats = self.stats
        for g in failed:
            port = g.port
            if port.ctrl.transmit_error():
                self._go_bus_off(port)
                stats.dropped += 1
                port.ctrl.dropped += 1
                if port.tx_fifo:
                    port.fifo_busy = False
            else:
                g.attempts += 1
                stats.retransmissions += 1
                heapq.heappush(self._heap, (g.key, g.seq, g))
        if self._bus_off:
            self._recover()
        if destroyed:  # after the counters moved, so an error-frame listener sees them
            self._error_frame(failed, end)
        if not winners:
            return
        w = winners[0]
        msg = w.msg
        msg.timestamp = end
        stats.frames += 1
        stats.bits += w.nominal + w.data
        self._slot_frames += 1
        if w.deadline is not None and end > w.deadline:
            stats.record_late(msg.arbitration_id, w.deadline, end)
            self._slot_late += 1
        for g in winners:
            port = g.port
            port.ctrl.transmit_ok()
            if port.tx_fifo:
                self._fifo_next(port)
        if self._rec_nonzero:
            senders = {g.port.ctrl for g in winners}
            for c in list(self._rec_nonzero):
                if c not in senders:
                    c.receive_ok()
                    if not c.rec:
                        self._rec_nonzero.discard(c)
        route = self._routes.get(msg.arbitration_id, msg.is_extended_id)
        if len(winners) == 1:
            sender = w.port
            for p in route:
                if p is not sender:
                    p.ctrl.rx_frames += 1
                    p.sink(msg)
        else:
            sending = {g.port for g in winners}
            for p in route:
                if p not in sending:
                    p.ctrl.rx_frames += 1
                    p.sink(msg)
        for g in winners:
            port = g.port
            if port.receive_own_messages and not port.ctrl.bus_off:
                echo = g.msg if g is not w else _copy(msg)
                echo.timestamp = end
                echo.is_rx = False
                port.sink(echo)
        if self.on_delivered is not None:
            self.on_delivered(msg)

    def _error_frame(self, failed: list[_Frame], end: float) -> None:
        self.stats.error_frames += 1
        transmitters = {g.port for g in failed}
        for p in self._ports:
            if p not in transmitters and not p.ctrl.bus_off:
                p.ctrl.receive_error()
                self._rec_nonzero.add(p.ctrl)
        first = failed[0].msg
        for p in self._ports:
            if p.receive_error_frames and not p.ctrl.bus_off:
                p.sink(
                    Message(
                        timestamp=end,
                        arbitration_id=first.arbitration_id,
                        is_extended_id=first.is_extended_id,
                        is_error_frame=True,
                        channel=self.channel,
                        is_rx=p not in transmitters,
                        dlc=0,
                    )
                )

    def _go_bus_off(self, port: Port) -> None:
        port.ctrl.recovery_mark = self._recessive
        self._bus_off.append(port)
        self._drop_pending(port)
        self._rec_nonzero.discard(port.ctrl)
        self._invalidate_routes()


def _copy(msg: Message) -> Message:
    return Message(
        timestamp=msg.timestamp,
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        channel=msg.channel,
        dlc=msg.dlc,
        data=bytearray(msg.data),
        is_fd=msg.is_fd,
        bitrate_switch=msg.bitrate_switch,
        error_state_indicator=msg.error_state_indicator,
    )
