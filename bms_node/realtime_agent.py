"""A node in real time: a :class:`BmsNode` stepped by its own timer, not by the Sync frames.

The bus simulator sends ``Sync(k)`` at wall time ``epoch + k * period_s / time_scale``. The
agent learns ``epoch`` from the Sync frames it receives (the smallest ``arrival - k * tick_wall``
seen: every Sync arrives at or after its send time, so the least delayed one is the best
estimate) and from then on runs its own timer of ``cycle_s`` wall seconds, phase-shifted by
``phase`` cycles from the epoch (default :func:`spread_phase`, between a quarter and three
quarters of a cycle: the tick's Meas frame is in, and the reply is on the bus well before the
next Sync). At each firing it reads its clock,
``t_sim = (now - epoch) * time_scale``, takes ``tick = floor(t_sim / period)`` and, when the
tick advanced, steps the node (estimators over the elapsed ticks with its latest Meas and its
neighbours' latest Est) and sends what the node answers (Est, Diag and Heartbeat every 10 ticks, Cmd).
Between firings it receives: Meas and Est frames go to the node, Sync frames set the clock
(those the node's Sync acceptance rule takes, dbc/syncrule.py; when the rule gives up the
provisional timeline of the first Sync, a forged one, for another, the epoch is learnt anew
from the Sync that replaced it, the node starts again there and the timer restarts). Once the
Sync of the tick its next firing answers is in, no Sync is due before that firing: the agent
sleeps until it and takes in what arrived meanwhile at the firing (the node uses it only
then), so a tick costs it a few wake-ups, not one per frame.

NMT as in :class:`bms_node.agent.NodeAgent`: the node's NMT frames go out as it queues them; with
a ``sync_timeout_s`` the node stops by itself on Sync silence, and after a pause (the loop's
clock jumped by more than that) the queue is discarded first (stale Syncs and all) and the node
waits, stopped, for the simulator's reset (:mod:`bms_node.sync_watch`). The end of a run
(``RunEnd``) forgets the epoch and stops the timer: the next run's Syncs set them anew.

Timing figures (:class:`TimerStats`): the firing intervals (period jitter = |interval - cycle|),
steps, ticks skipped (the timer came more than one tick late: the node resumes with a
one-period step from where it was, its frames of the skipped ticks are missing) and late
answers (the tick's last frame went out after the simulator's next Sync was due, its deadline:
``epoch + (tick + 1) * period / time_scale``); a skipped tick or a late answer is a deadline
miss (:attr:`TimerStats.deadline_misses`).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import can

from bms_node.agent import AgentThread
from bms_node.node import BmsNode
from bms_node.sync_watch import JUMP, SyncWatch, on_watch, send_watched
from dbc.errors import DecodeError


def percentiles_ms(values_s: list[float]) -> dict[str, float]:
    """p50, p99 and max of ``values_s`` (seconds) in milliseconds (nan when empty)."""
    if not values_s:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan}
    data = sorted(values_s)

    def pick(q: float) -> float:
        return data[min(len(data) - 1, max(0, math.ceil(q * len(data)) - 1))] * 1e3

    return {"p50": pick(0.50), "p99": pick(0.99), "max": data[-1] * 1e3}


@dataclass
class TimerStats:
    cycle_s: float
    intervals: list[float] = field(default_factory=list)  # wall s between firings
    steps: int = 0
    skipped: int = 0  # ticks the timer jumped over
    idle: int = 0  # firings with no new tick (timer faster than the ticks)
    stalls: list[tuple[int, int]] = field(default_factory=list)  # (tick, gap) of skips, first 1000
    late_answers: int = 0  # steps whose answer went out after their deadline (the next Sync)
    worst_late_s: float = 0.0  # the latest of them: wall s past the deadline

    @property
    def deadline_misses(self) -> int:
        """Ticks not answered before the simulator's next Sync: late answers + ticks skipped."""
        return self.late_answers + self.skipped

    def jitter(self) -> dict[str, float]:
        return percentiles_ms([abs(x - self.cycle_s) for x in self.intervals])

    def as_dict(self) -> dict:
        return {
            "cycle_ms": self.cycle_s * 1e3,
            "firings": len(self.intervals) + (1 if self.steps else 0),
            "steps": self.steps,
            "skipped": self.skipped,
            "idle": self.idle,
            "stalls": [list(x) for x in self.stalls],
            "late_answers": self.late_answers,
            "deadline_misses": self.deadline_misses,
            "worst_late_ms": self.worst_late_s * 1e3,
            "jitter_ms": self.jitter(),
        }

    def line(self) -> str:
        """The figures in one line (a node process prints it at exit)."""
        j = self.jitter()
        trio = " / ".join(
            "n/a" if math.isnan(j[k]) else f"{j[k]:.2f}" for k in ("p50", "p99", "max")
        )
        return (
            f"real time: {self.steps} steps, {self.deadline_misses} deadline misses "
            f"({self.late_answers} answers after the next Sync was due, worst "
            f"{self.worst_late_s * 1e3:.2f} ms late; {self.skipped} ticks skipped), timer "
            f"jitter p50/p99/max {trio} ms"
        )


def spread_phase(node_id: int) -> float:
    """Timer phase of a node in its cycle, in [0.25, 0.75): spread over the node ids (golden
    ratio), so that nodes on one machine do not all wake at the same instant and queue for the
    CPUs; every node still answers well after its Meas and well before the next Sync."""
    return 0.25 + 0.5 * ((node_id * 0.6180339887498949) % 1.0)


class RealtimeAgent(AgentThread):
    """Runs ``node`` on ``bus`` on its own timer, in a thread ``bms-node-rt-<id>``."""

    thread_prefix = "bms-node-rt"

    def __init__(
        self,
        node: BmsNode,
        bus: can.BusABC,
        cycle_s: float,
        time_scale: float,
        phase: float | None = None,
        sync_timeout_s: float | None = None,
    ) -> None:
        if cycle_s <= 0 or time_scale <= 0:
            raise ValueError("cycle_s and time_scale must be positive")
        self.node = node
        self.bus = bus
        self.cycle_s = cycle_s
        self.time_scale = time_scale
        self.phase = spread_phase(node.node_id) if phase is None else phase
        self.stats = TimerStats(cycle_s)
        self.watch = SyncWatch(sync_timeout_s)
        self.sent = 0
        self.received = 0
        self.error: BaseException | None = None
        self.epoch: float | None = None  # wall (monotonic) time of simulated t = 0
        self._period_ms: float | None = None
        self._est_ids = {node.codec.frame_id("Est", j): j for j in node.neighbours}
        self._sync_id = node.codec.frame_id("Sync")
        self._heard: set[int] = set()  # neighbours whose Est arrived since the last step
        self._sync_tick: int | None = None  # tick of the last Sync taken (the clock's)
        self._restart = False  # the epoch restarted on a new timeline: the timer restarts
        self._ends = node.run_ends  # RunEnd frames the node took (a new one: the run is over)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _on_sync(self, msg: can.Message, now: float) -> None:
        node = self.node
        try:
            d = node.checker.check(msg)
        except DecodeError:
            return  # counted by the node's checker
        tick, period_ms = int(d.signals["Tick"]), float(d.signals["PeriodMs"])
        self._period_ms = period_ms
        tick_wall = period_ms / 1e3 / self.time_scale
        estimate = now - tick * tick_wall
        if node.checker.sync_rule.restarted:
            # the Sync rule gave up the provisional timeline of the node's first Sync (a
            # forged one) for this one (dbc/syncrule.py): the epoch learnt from it is
            # dropped, the node starts again here and the timer restarts from this schedule
            node.restart_clock(tick)
            self.epoch = estimate
            self._restart = True
        elif self.epoch is None or estimate < self.epoch:
            self.epoch = estimate
        self._sync_tick = tick

    def _tick_of(self, slot: int) -> int:
        """The tick timer slot ``slot`` steps: the simulated time of the slot, in periods."""
        period_ms = self._period_ms
        assert period_ms is not None  # the timer runs from a Sync's epoch and period
        t_sim = (slot + self.phase) * self.cycle_s * self.time_scale
        return math.floor(t_sim / (period_ms / 1e3) + 1e-9)

    def _fire(self, slot: int) -> None:
        """Step the node for timer slot ``slot`` (its tick: the simulated time of the slot)."""
        node = self.node
        period_ms = self._period_ms
        assert period_ms is not None  # the timer runs from a Sync's epoch and period
        period_s = period_ms / 1e3
        tick = self._tick_of(slot)
        last = node.last_tick
        if tick < 0 or (last is not None and tick <= last):
            self.stats.idle += 1
            return
        gap = 1 if last is None else tick - last
        self.stats.skipped += gap - 1
        if gap > 1 and len(self.stats.stalls) < 1000:
            self.stats.stalls.append((tick, gap))
        # neighbours heard since the last step count as heard at tick - 1; a stalled node
        # resumes with one period's step (see BmsNode.step)
        out = node.step(tick, period_ms, heard=self._heard, resume=gap > 1)
        self._heard.clear()
        if out:
            self.stats.steps += 1
        self._send(out)
        if out and self.epoch is not None and node.nmt.operational:
            # its deadline: the simulator's next Sync (epoch: the least delayed Sync's estimate)
            late = time.monotonic() - (self.epoch + (tick + 1) * period_s / self.time_scale)
            if late > 0.0:
                self.stats.late_answers += 1
                self.stats.worst_late_s = max(self.stats.worst_late_s, late)

    def _send(self, frames: list[can.Message]) -> None:
        if frames:
            self.sent += send_watched(self.bus, frames, self.watch, self.node)

    def _take(self, msg: can.Message) -> None:
        """One received frame: Sync sets the clock, Meas and neighbours' Est go to the node."""
        node = self.node
        self.received += 1
        if msg.arbitration_id == self._sync_id:
            now = time.monotonic()
            self.watch.synced(now)
            self._on_sync(msg, now)
        elif node.wants(msg.arbitration_id):
            self._send(node.on_frame(msg))  # NMT frames (boot-up, heartbeat) when any
            if node.run_ends != self._ends:  # the run is over: no epoch, no timer, no Sync due
                self._ends = node.run_ends
                self.epoch = self._period_ms = None
                self._restart = True
                self._heard.clear()
                self.watch.rearm()
                return
            j = self._est_ids.get(msg.arbitration_id)
            if j is not None and node.neighbours[j].tick is not None:
                self._heard.add(j)  # accepted (a dropped frame leaves tick alone)

    def _run(self) -> None:
        bus = self.bus
        slot: int | None = None  # next timer slot: due at epoch + (slot + phase) * cycle
        last_fire: float | None = None
        cycle = self.cycle_s
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                event = self.watch.check(now)
                if event is not None:
                    for frame in on_watch(event, self.watch, self.node, bus):
                        bus.send(frame)
                        self.sent += 1
                    if event == JUMP:
                        slot = None  # the timer restarts from the Sync schedule
                if self._restart:  # the clock restarted on a new timeline (_on_sync)
                    self._restart = False
                    slot = None
                next_fire = None
                if self.epoch is not None:
                    if slot is None:  # first firing: the next slot of the Sync schedule
                        slot = max(math.ceil((now - self.epoch) / cycle - self.phase), 0)
                    next_fire = self.epoch + (slot + self.phase) * cycle
                    if now >= next_fire:
                        # the timer fired at ``now`` (its jitter: the time taken in below is
                        # work, not timer); take in what is queued first (after a stall: the
                        # latest Meas and neighbour estimates), then step; a firing later than
                        # one cycle skips to the current slot, a late one within the cycle
                        # still steps its own slot's tick (no drift)
                        if last_fire is not None:
                            self.stats.intervals.append(now - last_fire)
                        last_fire = now
                        for _ in range(10_000):
                            queued = bus.recv(0.0)
                            if queued is None:
                                break
                            self._take(queued)
                        if self._restart:
                            continue  # the next firing is the new timeline's (loop's top)
                        now = time.monotonic()
                        current = math.floor((now - self.epoch) / cycle - self.phase)
                        slot = max(slot, current)
                        self._fire(slot)
                        slot += 1
                        continue
                    sync = self._sync_tick
                    if sync is not None and sync >= self._tick_of(slot):
                        # the Sync this firing answers is in: none is due before the firing
                        self._sync_tick = None
                        self._stop.wait(next_fire - now)
                        continue
                wait = 0.05 if next_fire is None else min(next_fire - now, 0.05)
                msg = bus.recv(max(wait, 0.0))
                if msg is not None:
                    self._take(msg)
        except BaseException as exc:  # reported by the runner
            self.error = exc
