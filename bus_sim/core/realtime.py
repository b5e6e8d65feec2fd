"""The real-time clock: the simulator on its own wall-clock timer, the nodes on theirs.

Simulated time = wall time x ``time_scale``. The simulator's timer fires once per simulated
period (``period_s / time_scale`` wall seconds; by default ``time_scale = period_s / cycle``, so
one tick per node cycle); at firing k, driving a :class:`bus_sim.core.engine.TickEngine`, it

1. takes the set-points of the Cmd frames received since the last firing (the latest per node;
   a node without a new one keeps its last, as a converter holds its reference),
2. advances the plant over the *measured* wall interval since the last firing (x time_scale),
3. sends the tick's frames (fault frames, ``Meas(k)`` per live node, ``Sync(k)``), logs the
   ground truth,

and between firings receives and logs every frame (log time: simulated time of arrival).
The nodes run :class:`bms_node.realtime_agent.RealtimeAgent`: their own timer of ``cycle``
wall seconds (the DBC's GenMsgCycleTime of Sync, 100 ms, or ``--cycle-ms``), phase-locked to
the Sync schedule at a phase between a quarter and three quarters of a cycle.

Per node the clock counts its Cmd frames of tick k as *on time* (arrived before Sync(k+1)),
*late* (an older tick's, arriving after that) or *missed* (none for tick k), measures the
arrival jitter of its Cmd frames (|interval - simulator period|), and detects a node silent
for ``silence_ticks`` periods it listened through on time (:class:`bus_sim.core.liveness.
SilenceMonitor`; a ``heartbeat_loss`` event, a ``node_rejoin`` event when it is heard again).
Unlike lockstep, a detected loss does not change the plant: a stalled node is silent too, and
the converter holds its last set-point; the metrics (:func:`bus_sim.analysis.realtime_metrics.
realtime_metrics`) take the node out from the tick after it was last heard. The silence
threshold in wall time is ``silence_ticks * period_s / time_scale``
(:meth:`RealtimeReport.silence_line`). Nodes report their own timer jitter and deadline misses
(answers after the next Sync was due, ticks skipped; in-process: the agents; node processes:
a ``realtime-stats`` JSON line on stderr at exit, :func:`parse_node_stats`). A run whose nodes
missed deadlines, or whose simulator fired late, is overloaded (:meth:`RealtimeReport.overload`):
its verdict says so in one line and fails ``--check`` (:mod:`bus_sim.analysis.outcome`).

A real-time run is not deterministic (the scheduling decides which neighbour estimate a node
has at its firing); its log reads back like a lockstep log (frames grouped by Sync).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from bms_node.realtime_agent import percentiles_ms
from bus_sim.core.drive import drive
from bus_sim.core.engine import TickEngine
from bus_sim.core.liveness import LostNode, SilenceMonitor
from bus_sim.core.result import BusRunResult
from dbc.errors import BessHilError

if TYPE_CHECKING:
    from hil_scenarios.model import Scenario

#: First word of the JSON line a real-time node process prints on stderr at exit.
STATS_PREFIX = "realtime-stats "
#: Python thread switch interval in in-process real-time runs (s; Python's default is 5 ms).
REALTIME_SWITCH_S = 5e-4


def dbc_cycle_ms() -> float:
    """GenMsgCycleTime of the Sync message in the DBC (100 ms)."""
    from dbc.codec import get_codec

    return float(get_codec().messages["Sync"].cycle_time_ms or 100)


#: Bounds of the simulator's period in wall time (one real-time tick), s: a timer finer than a
#: millisecond only spins, one longer than an hour is a run nobody watches (and waits that
#: long overflow ``threading``'s timeouts far beyond it).
MIN_TICK_WALL_S = 1e-3
MAX_TICK_WALL_S = 3600.0
#: Relative tolerance of ``--cycle-ms`` against the cycle ``--time-scale`` implies.
CYCLE_REL_TOL = 1e-9


class RealtimeOptionError(BessHilError, ValueError):
    """``--cycle-ms`` / ``--time-scale`` out of range or contradicting each other."""


@dataclass(frozen=True)
class RealtimeOptions:
    cycle_s: float  # node timer, wall s
    time_scale: float  # simulated s per wall s

    @classmethod
    def make(
        cls, scenario: Scenario, cycle_ms: float | None = None, time_scale: float | None = None
    ) -> RealtimeOptions:
        """The options of a real-time run: one tick per node cycle.

        The simulator fires every ``period_s / time_scale`` wall seconds, a node every
        ``cycle`` s; both are the same period. ``--cycle-ms`` alone sets the cycle (and the
        time scale ``period_s / cycle``), ``--time-scale`` alone the time scale (and the cycle
        ``period_s / time_scale``), neither: the DBC's 100 ms. Both given must agree within a
        relative 1e-9, and the period must be 1 ms .. 1 h of wall time (one line otherwise).
        """
        for option, value in (("--cycle-ms", cycle_ms), ("--time-scale", time_scale)):
            if value is not None and not (math.isfinite(value) and value > 0):
                raise RealtimeOptionError(f"{option} {value:g}: must be a positive number")
        period_s = scenario.timing.period_s
        if cycle_ms is not None and time_scale is not None:
            implied_ms = period_s / time_scale * 1e3
            if not math.isclose(implied_ms, cycle_ms, rel_tol=CYCLE_REL_TOL, abs_tol=0.0):
                raise RealtimeOptionError(
                    f"--cycle-ms {cycle_ms:g} and --time-scale {time_scale:g} disagree: "
                    f"--time-scale {time_scale:g} makes the simulator's period "
                    f"{period_s:g} s / {time_scale:g} = {implied_ms:.6g} ms of wall time, "
                    f"--cycle-ms {cycle_ms:g} times the nodes at {cycle_ms:g} ms (one tick per "
                    f"cycle: --time-scale {period_s * 1e3 / cycle_ms:.6g}); give only one"
                )
            cycle_s = cycle_ms / 1e3
        elif time_scale is not None:
            cycle_s = period_s / time_scale
        else:
            cycle_s = (cycle_ms if cycle_ms is not None else dbc_cycle_ms()) / 1e3
            time_scale = period_s / cycle_s
        tick_wall = period_s / time_scale
        if not MIN_TICK_WALL_S <= tick_wall <= MAX_TICK_WALL_S:
            option = (
                f"--time-scale {time_scale:g}" if cycle_ms is None else f"--cycle-ms {cycle_ms:g}"
            )
            raise RealtimeOptionError(
                f"{option}: the simulator's period would be {period_s:g} s / {time_scale:g} = "
                f"{tick_wall:.6g} s of wall time; a real-time tick takes 1 ms .. 1 h "
                f"(--time-scale {period_s / MAX_TICK_WALL_S:.6g} .. "
                f"{period_s / MIN_TICK_WALL_S:.6g} for a {period_s:g} s period)"
            )
        return cls(cycle_s=cycle_s, time_scale=time_scale)

    @classmethod
    def from_args(cls, args, scenario: Scenario) -> RealtimeOptions:
        return cls.make(scenario, args.cycle_ms, args.time_scale)

    def tick_wall_s(self, scenario: Scenario) -> float:
        """Wall seconds of one simulated period: the simulator's timer."""
        return scenario.timing.period_s / self.time_scale

    def node_args(self) -> list[str]:
        """``bess-hil node`` options for this mode."""
        return [
            "--realtime",
            "--time-scale",
            repr(self.time_scale),
            "--cycle-ms",
            repr(self.cycle_s * 1e3),
        ]


#: The ``/sim/events`` kind the runners log at the end of an overloaded real-time run
#: (``detail``: ``deadline_misses`` per node, ``sim_late``), so that a log read alone
#: (``bess-hil report``) is judged as the run was (bus_sim/analysis/outcome.py).
OVERLOAD_EVENT = "realtime_overload"
#: A real-time run is overloaded when a node missed more than this share of its deadlines,
#: or the simulator fired late more often than this share of its firings.
OVERLOAD_SHARE = 0.01


@dataclass
class NodeRealtime:
    node: int
    on_time: int = 0
    late: int = 0
    missed: int = 0
    arrivals: list[float] = field(default_factory=list)  # wall intervals between Cmd arrivals
    timer: dict | None = None  # the node's own TimerStats.as_dict(), when known
    max_xi: float | None = None  # from the log

    @property
    def deadline_misses(self) -> int | None:
        """The node's own count of ticks not answered before the next Sync (late answers and
        ticks skipped; None: the node reported no figures)."""
        if self.timer is None:
            return None
        return int(self.timer.get("deadline_misses", self.timer.get("skipped", 0)))


@dataclass
class RealtimeReport:
    tick_wall_s: float
    time_scale: float
    nodes: dict[int, NodeRealtime]
    sim_intervals: list[float] = field(default_factory=list)
    sim_late: int = 0  # simulator firings later than half a period
    silence_ticks: int | None = None  # periods of silence after which a node is declared lost

    def silence_line(self) -> str:
        """The simulator's silence threshold in ticks and wall milliseconds."""
        if self.silence_ticks is None:
            return "silence threshold: n/a"
        return (
            f"silence threshold: {self.silence_ticks} ticks = "
            f"{self.silence_ticks * self.tick_wall_s * 1e3:g} ms wall (a node unheard that long "
            "is declared lost)"
        )

    def overload(self) -> dict[int, int] | None:
        """Deadline misses per node (the nodes' own counts; nodes that reported none are left
        out) when the run was overloaded: a node missed more than :data:`OVERLOAD_SHARE` of
        its ticks' deadlines, or the simulator fired late more than that share of its
        firings; None when it was not (a few misses of a long run are its jitter, shown in
        the table, not an overload)."""
        misses = {nid: r.deadline_misses for nid, r in self.nodes.items()}
        known = {nid: m for nid, m in misses.items() if m is not None}
        over = any(
            m > OVERLOAD_SHARE * max(self.nodes[nid].on_time + self.nodes[nid].late
                                     + self.nodes[nid].missed, 1)
            for nid, m in known.items()
        )  # fmt: skip
        if not over and not self.sim_late > OVERLOAD_SHARE * (len(self.sim_intervals) + 1):
            return None
        return known

    def log_overload(self, log, t_h: float) -> None:
        """Write :data:`OVERLOAD_EVENT` to ``log`` (a :class:`bus_sim.logs.runlog.RunLog`) at
        simulated time ``t_h`` when the run was overloaded; nothing otherwise."""
        misses = self.overload()
        if misses is not None and log is not None:
            log.event(t_h, OVERLOAD_EVENT, None,
                      deadline_misses={str(k): v for k, v in sorted(misses.items())},
                      sim_late=int(self.sim_late))  # fmt: skip

    def sim_jitter(self) -> dict[str, float]:
        return percentiles_ms([abs(x - self.tick_wall_s) for x in self.sim_intervals])

    def arrival_jitter(self, nid: int) -> dict[str, float]:
        return percentiles_ms([abs(x - self.tick_wall_s) for x in self.nodes[nid].arrivals])

    def set_max_xi_from_trace(self, trace) -> None:
        """Per node: max |xi| over its edges (both channels) from a log's trace."""
        pos = {nid: i for i, nid in enumerate(trace.node_ids)}
        for nid, rec in self.nodes.items():
            cols = [e for e, (a, b) in enumerate(trace.edges) if nid in (a, b)]
            if not cols or nid not in pos:
                continue
            rec.max_xi = float(max(trace.xi_power[:, cols].max(), trace.xi_soc[:, cols].max()))

    def format(self) -> str:
        def trio(d: dict[str, float]) -> str:
            return " / ".join("n/a" if math.isnan(d[k]) else f"{d[k]:.2f}" for k in d)

        sj = self.sim_jitter()
        lines = [
            f"real time: x{self.time_scale:g}, simulator period {self.tick_wall_s * 1e3:g} ms "
            f"wall; simulator jitter p50/p99/max {trio(sj)} ms, {self.sim_late} firings late; "
            + self.silence_line(),
            "node  timer jitter p50/p99/max ms  Cmd arrival jitter ms  on time  late  missed  "
            "skipped  deadline misses  max |xi|",
        ]
        for nid, rec in sorted(self.nodes.items()):
            timer = "n/a" if rec.timer is None else trio(rec.timer["jitter_ms"])
            skipped = "n/a" if rec.timer is None else str(rec.timer["skipped"])
            misses = "n/a" if rec.deadline_misses is None else str(rec.deadline_misses)
            xi = "n/a" if rec.max_xi is None else f"{rec.max_xi:.3f}"
            lines.append(
                f"{nid:>4}  {timer:<28}  {trio(self.arrival_jitter(nid)):<21}  {rec.on_time:>7}  "
                f"{rec.late:>4}  {rec.missed:>6}  {skipped:>7}  {misses:>15}  {xi}"
            )
        return "\n".join(lines)

    def as_dict(self) -> dict:
        return {
            "tick_wall_ms": self.tick_wall_s * 1e3,
            "time_scale": self.time_scale,
            "sim_jitter_ms": self.sim_jitter(),
            "sim_late": self.sim_late,
            "silence_ticks": self.silence_ticks,
            "silence_ms": None
            if self.silence_ticks is None
            else self.silence_ticks * self.tick_wall_s * 1e3,
            "nodes": {
                nid: {
                    "on_time": r.on_time,
                    "late": r.late,
                    "missed": r.missed,
                    "arrival_jitter_ms": self.arrival_jitter(nid),
                    "timer": r.timer,
                    "deadline_misses": r.deadline_misses,
                    "max_xi": r.max_xi,
                }
                for nid, r in self.nodes.items()
            },
        }


class RealtimeClock:
    """Drives a :class:`TickEngine` on wall time; see the module docstring."""

    def __init__(
        self,
        options: RealtimeOptions,
        *,
        on_tick: Callable[[int], None] | None = None,
        on_lost: Callable[[LostNode], None] | None = None,
        progress=None,
    ) -> None:
        self.options = options
        self.on_tick = on_tick
        self.on_lost = on_lost
        self.progress = progress
        self.lost_nodes: list[LostNode] = []
        self.rejoins = 0
        self.report: RealtimeReport | None = None
        #: Epoch time (s) of tick 0's firing due time, once the clock runs (a wall-clock wire
        #: puts its ticks there: :meth:`bus_sim.simbus.Medium.set_schedule`).
        self.t0_wall: float | None = None

    def run(self, engine: TickEngine) -> BusRunResult:
        sc = engine.scenario
        ids = engine.ids
        self.engine = engine
        self.tick_wall = tick_wall = self.options.tick_wall_s(sc)
        self.report = RealtimeReport(
            tick_wall,
            self.options.time_scale,
            {nid: NodeRealtime(nid) for nid in ids},
            silence_ticks=sc.timing.silence_ticks,
        )
        self.monitor: SilenceMonitor = SilenceMonitor(ids, sc.timing.silence_ticks)
        engine.nmt.monitor = self.monitor  # a rejoin (boot-up) is watched again
        self._window = 0  # windows listened through on time (the monitor's clock)
        self._heard_tick: dict[int, int | None] = {nid: None for nid in ids}
        self._pending: dict[int, int] = {}  # node -> counter of a Cmd not in its window
        # what start-up built (modules, scenario, codec tables, the engine) lives as long as the
        # run: out of the collector's way, so that its full collections, which walk every
        # tracked object and stall the clock for milliseconds, do not walk it again and again
        import gc

        gc.collect()
        gc.freeze()
        try:
            return drive(engine, self.progress, self._ticks(engine))
        finally:
            gc.unfreeze()

    def _ticks(self, engine: TickEngine) -> Iterator[float]:
        report = self.report
        assert report is not None  # made by run()
        ids = engine.ids
        tick_wall = self.tick_wall
        drain_max = 8 * len(ids) + 8  # frames taken in past a firing's due time
        n_ticks = engine.scenario.timing.n_ticks
        result = engine.result
        scale = self.options.time_scale
        t0 = time.monotonic()
        self.t0_wall = time.time()
        last_t_s = 0.0  # log times stay monotonic
        last_fire: float | None = None
        last_cmd_at: dict[int, float] = {}
        got_cmd: dict[int, set] = {nid: set() for nid in ids}  # Cmd counters this window
        prev_late = False
        k = 0
        while k <= n_ticks + 1:
            due = t0 + k * tick_wall
            # ---------------------------------------------------- receive until due
            overdue = 0
            while True:
                now = time.monotonic()
                # past due: still take what is queued (a stalled simulator must not
                # take its nodes for silent), at most a tick's worth, then fire
                if now >= due:
                    overdue += 1
                    if overdue > drain_max:
                        break
                msg = engine.recv(max(due - now, 0.0))
                if msg is None:
                    if now >= due:
                        break
                    continue
                arrived = time.monotonic()
                t_s = max((arrived - t0) * scale, last_t_s)
                last_t_s = t_s
                stale = engine.stale_at_receipt(msg)  # (account forgets it)
                decoded = engine.account(msg, k - 1, t_s, True)
                nid = engine.node_of.get(msg.arbitration_id)
                # an answer of a node the NMT master stopped (stale) is no sign of life
                if nid is not None and not stale:
                    self.monitor.heard(nid, self._window)
                    self._heard_tick[nid] = max(k - 1, 0)
                    if nid in self.monitor.declared and decoded is not None:
                        self._rejoin(nid, k)
                nid = engine.command(decoded)
                if nid is None or decoded is None:  # (a commanding frame is a decoded one)
                    continue
                got_cmd[nid].add(decoded.counter)
                if nid in last_cmd_at:
                    report.nodes[nid].arrivals.append(arrived - last_cmd_at[nid])
                last_cmd_at[nid] = arrived
            if k == n_ticks + 1:
                self._account(k - 1, got_cmd, final=True)
                break
            # ---------------------------------------------------- firing k
            fire = time.monotonic()
            late = fire - due > tick_wall / 2
            if late:
                report.sim_late += 1
            # silence is counted in windows the simulator listened through on time
            # (a stalled simulator, or a stalled machine, does not make nodes lost)
            if k > 0 and not late and not prev_late:
                self._window += 1
            prev_late = late
            if last_fire is not None:
                report.sim_intervals.append(fire - last_fire)
                # the plant advances over the measured wall interval
                engine.advance((fire - last_fire) * scale / 3600.0, engine.alive(k - 1))
            last_fire = fire
            if k > 0:
                self._account(k - 1, got_cmd)
                self._detect(k - 1)
            t_s = max((fire - t0) * scale, last_t_s)
            last_t_s = t_s
            t_h = k * engine.dt_h
            alive = engine.begin(k, t_h)
            engine.hold_lost(alive)
            load = engine.loads((fire - t0) * scale / 3600.0)
            for msg in engine.send_tick(k, load, alive):
                engine.account(msg, k, t_s, False)
            engine.truth(k, t_h, load, alive)
            result.ticks = k + 1
            if self.on_tick is not None:
                self.on_tick(k)
            k += 1
            yield t_h

    def _account(self, tick: int, got_cmd: dict[int, set], final: bool = False) -> None:
        """Classify each live node's Cmd of ``tick`` (counters seen in its window ``got_cmd``).

        On time: in its own window. Late: in the next window (decided one window later).
        Missed: in neither.
        """
        pending = self._pending
        report = self.report
        assert report is not None  # made by run()
        for nid in self.engine.ids:
            seen = got_cmd[nid]
            got_cmd[nid] = set()
            rec = report.nodes[nid]
            if nid in pending:  # the previous tick's Cmd, looked for in this window
                if pending.pop(nid) in seen:
                    rec.late += 1
                else:
                    rec.missed += 1
            if tick >= self.engine.dead_from[nid]:
                continue
            if tick % 16 in seen:
                rec.on_time += 1
            elif final:
                rec.missed += 1
            else:
                pending[nid] = tick % 16

    def _rejoin(self, nid: int, tick: int) -> None:
        """A node declared lost is heard again: it is a live node from ``tick`` on."""
        self.monitor.declared.discard(nid)
        if nid in self.engine.scripted_loss:
            return
        self.rejoins += 1
        self.engine.event(tick * self.engine.dt_h, "node_rejoin", nid)

    def _detect(self, tick: int) -> None:
        engine = self.engine
        watched = [nid for nid in engine.ids if tick < engine.dead_from[nid]]
        for nid in self.monitor.lost(self._window, watched):
            lost = LostNode(nid, tick, tick * engine.dt_h, self._heard_tick[nid])
            self.lost_nodes.append(lost)
            # reported only: in real time a stalled node (or machine) is silent too, and the
            # plant keeps its last set-point and measuring it (a converter holds its
            # reference); it is taken back when heard again (node_rejoin)
            engine.heartbeat_loss(lost, self.monitor.silence_ticks)
            if self.on_lost is not None:
                self.on_lost(lost)


def parse_node_stats(stderr: str) -> dict | None:
    """The ``realtime-stats`` JSON line a real-time node process prints at exit."""
    for line in reversed(stderr.splitlines()):
        if line.startswith(STATS_PREFIX):
            try:
                return json.loads(line[len(STATS_PREFIX) :])
            except ValueError:
                return None
    return None
