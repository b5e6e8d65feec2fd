"""Real-time mode: the simulator and every node on their own wall-clock timers.

Simulated time = wall time x ``time_scale``. The simulator's timer fires once per simulated
period (``period_s / time_scale`` wall seconds; by default ``time_scale = period_s / cycle``, so
one tick per node cycle); at firing k it

1. takes the set-points of the Cmd frames received since the last firing (the latest per node;
   a node without a new one keeps its last, as a converter holds its reference),
2. advances the plant over the *measured* wall interval since the last firing (x time_scale),
3. sends ``Meas(k)`` per live node and ``Sync(k)``, logs the ground truth,

and between firings receives and logs every frame (log time: simulated time of arrival).
The nodes run :class:`bms_node.realtime_agent.RealtimeAgent`: their own timer of ``cycle``
wall seconds (the DBC's GenMsgCycleTime of Sync, 100 ms, or ``--cycle-ms``), phase-locked to
the Sync schedule at a phase between a quarter and three quarters of a cycle.

Per node the simulator counts its Cmd frames of tick k as *on time* (arrived before Sync(k+1)),
*late* (an older tick's, arriving after that) or *missed* (none for tick k), measures the
arrival jitter of its Cmd frames (|interval - simulator period|), and detects a node silent
for ``silence_ticks`` periods it listened through on time (:class:`bus_sim.liveness.
SilenceMonitor`; a ``heartbeat_loss`` event, a ``node_rejoin`` event when it is heard again).
Unlike lockstep, a detected loss does not change the plant: a stalled node is silent too, and
the converter holds its last set-point; the metrics (:func:`realtime_metrics`) take the node
out from the tick after it was last heard. Nodes report their own timer jitter (in-process:
the agents; node processes: a ``realtime-stats`` JSON line on stderr at exit).

A real-time run is not deterministic (the scheduling decides which neighbour estimate a node
has at its firing); its log reads back like a lockstep log (frames grouped by Sync).
"""

from __future__ import annotations

import functools
import json
import math
import sys
import time
from collections import Counter
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field

import can
import numpy as np

from bms_node.codec import get_codec
from bms_node.errors import BessHilError, DecodeError, RunError
from bms_node.realtime_agent import RealtimeAgent, percentiles_ms
from bus_sim.busmaster import BusRunResult, plant_frames
from bus_sim.faults import MeasLoss
from bus_sim.liveness import HEARTBEAT_LOSS, LostNode, SilenceMonitor
from bus_sim.loads import LoadSet
from bus_sim.plant import PlantParams, step_held
from bus_sim.reference import loss_times
from bus_sim.runlog import RunLog

#: First word of the JSON line a real-time node process prints on stderr at exit.
STATS_PREFIX = "realtime-stats "
#: Python thread switch interval in in-process real-time runs (s; Python's default is 5 ms).
REALTIME_SWITCH_S = 5e-4


def dbc_cycle_ms() -> float:
    """GenMsgCycleTime of the Sync message in the DBC (100 ms)."""
    return float(get_codec().messages["Sync"].cycle_time_ms or 100)


@dataclass(frozen=True)
class RealtimeOptions:
    cycle_s: float  # node timer, wall s
    time_scale: float  # simulated s per wall s

    @classmethod
    def make(cls, scenario, cycle_ms: float | None = None, time_scale: float | None = None):
        if cycle_ms is not None and cycle_ms <= 0:
            raise BessHilError(f"--cycle-ms {cycle_ms:g}: must be positive")
        if time_scale is not None and time_scale <= 0:
            raise BessHilError(f"--time-scale {time_scale:g}: must be positive")
        cycle_s = (cycle_ms if cycle_ms is not None else dbc_cycle_ms()) / 1e3
        if time_scale is None:
            time_scale = scenario.timing.period_s / cycle_s
        return cls(cycle_s=cycle_s, time_scale=time_scale)

    @classmethod
    def from_args(cls, args, scenario) -> RealtimeOptions:
        return cls.make(
            scenario, getattr(args, "cycle_ms", None), getattr(args, "time_scale", None)
        )

    def tick_wall_s(self, scenario) -> float:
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


@dataclass
class NodeRealtime:
    node: int
    on_time: int = 0
    late: int = 0
    missed: int = 0
    arrivals: list[float] = field(default_factory=list)  # wall intervals between Cmd arrivals
    timer: dict | None = None  # the node's own TimerStats.as_dict(), when known
    max_xi: float | None = None  # from the log


@dataclass
class RealtimeReport:
    tick_wall_s: float
    time_scale: float
    nodes: dict[int, NodeRealtime]
    sim_intervals: list[float] = field(default_factory=list)
    sim_late: int = 0  # simulator firings later than half a period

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
            f"wall; simulator jitter p50/p99/max {trio(sj)} ms, {self.sim_late} firings late",
            "node  timer jitter p50/p99/max ms  Cmd arrival jitter ms  on time  late  missed  "
            "skipped  max |xi|",
        ]
        for nid, rec in sorted(self.nodes.items()):
            timer = "n/a" if rec.timer is None else trio(rec.timer["jitter_ms"])
            skipped = "n/a" if rec.timer is None else str(rec.timer["skipped"])
            xi = "n/a" if rec.max_xi is None else f"{rec.max_xi:.3f}"
            lines.append(
                f"{nid:>4}  {timer:<28}  {trio(self.arrival_jitter(nid)):<21}  {rec.on_time:>7}  "
                f"{rec.late:>4}  {rec.missed:>6}  {skipped:>7}  {xi}"
            )
        return "\n".join(lines)

    def as_dict(self) -> dict:
        return {
            "tick_wall_ms": self.tick_wall_s * 1e3,
            "time_scale": self.time_scale,
            "sim_jitter_ms": self.sim_jitter(),
            "sim_late": self.sim_late,
            "nodes": {
                nid: {
                    "on_time": r.on_time,
                    "late": r.late,
                    "missed": r.missed,
                    "arrival_jitter_ms": self.arrival_jitter(nid),
                    "timer": r.timer,
                    "max_xi": r.max_xi,
                }
                for nid, r in self.nodes.items()
            },
        }


class RealtimeMaster:
    """The bus simulator on its own timer; see the module docstring."""

    def __init__(
        self,
        scenario,
        bus: can.BusABC,
        options: RealtimeOptions,
        log: RunLog | None = None,
        channel: str = "can0",
        progress=None,
        on_tick: Callable[[int], None] | None = None,
        on_lost: Callable[[LostNode], None] | None = None,
        on_node_loss: Callable[[int], None] | None = None,
    ) -> None:
        self.scenario = scenario
        self.bus = bus
        self.options = options
        self.log = log
        self.channel = channel
        self.progress = progress
        self.on_tick = on_tick
        self.on_lost = on_lost
        self.on_node_loss = on_node_loss
        self.codec = get_codec()
        self.checker = self.codec.checker()
        self.meas_loss = MeasLoss(scenario)
        self.ids = scenario.node_ids
        self.dt_h = scenario.timing.period_h
        self.period_ms = int(round(scenario.timing.period_s * 1000))
        self.tick_wall = options.tick_wall_s(scenario)
        self.loads = LoadSet(scenario.nodes)
        self.params = PlantParams()
        self.dead_from = {
            nid: (math.inf if math.isinf(t) else math.ceil(t / self.dt_h - 1e-9))
            for nid, t in zip(self.ids, loss_times(scenario))
        }
        self._scripted_loss = {nid for nid, t in self.dead_from.items() if not math.isinf(t)}
        self.monitor = SilenceMonitor(self.ids, scenario.timing.silence_ticks)
        self._window = 0  # windows listened through on time (the monitor's clock)
        self._drain_max = 8 * len(self.ids) + 8  # frames taken in past a firing's due time
        self._heard_tick: dict[int, int | None] = {nid: None for nid in self.ids}
        self.report = RealtimeReport(
            self.tick_wall, options.time_scale, {nid: NodeRealtime(nid) for nid in self.ids}
        )
        self.lost_nodes: list[LostNode] = []
        self.rejoins = 0
        self._lost_reported: set[int] = set()
        self._node_of = {}
        for nid in self.ids:
            for kind in ("Cmd", "Est", "Diag", "Heartbeat"):
                self._node_of[self.codec.frame_id(kind, nid)] = nid
        self._cmd_ids = {self.codec.frame_id("Cmd", nid): nid for nid in self.ids}
        self._hb_ids = {self.codec.frame_id("Heartbeat", nid) for nid in self.ids}

    def _log(self, msg: can.Message, tick: int, t_s: float, is_rx: bool, result) -> object:
        msg.timestamp = t_s
        msg.channel = self.channel
        msg.is_rx = is_rx
        try:
            decoded = self.checker.check(msg)
        except DecodeError as exc:
            result.drops[exc.kind] += 1
            decoded = None
        if decoded is not None:
            result.frame_counts[decoded.kind] += 1
        result.frames += 1
        if self.log is not None:
            self.log.frame(msg, decoded, tick)
        return decoded

    def _is_boot_up(self, msg: can.Message) -> bool:
        if msg.arbitration_id not in self._hb_ids:
            return False
        try:
            return self.codec.decode(msg).signals["NodeState"] == 0
        except DecodeError:
            return False

    def run(self) -> BusRunResult:
        sc = self.scenario
        n_ticks = sc.timing.n_ticks
        pos = {nid: i for i, nid in enumerate(self.ids)}
        soc = np.array([node.soc0 for node in sc.nodes], dtype=float)
        power = np.zeros(len(self.ids))
        result = BusRunResult(ticks=0, frames=0, wall_s=0.0, frame_counts=Counter())
        scale = self.options.time_scale
        started = time.perf_counter()
        t0 = time.monotonic()
        last_t_s = 0.0  # log times stay monotonic
        last_fire: float | None = None
        last_cmd_at: dict[int, float] = {}
        got_cmd: dict[int, set] = {nid: set() for nid in self.ids}  # Cmd counters this window
        self._pending: dict[int, int] = {}  # node -> counter of a Cmd not in its window
        lost_reported = self._lost_reported = set()
        prev_late = False
        k = 0
        try:
            while k <= n_ticks + 1:
                due = t0 + k * self.tick_wall
                # ---------------------------------------------------- receive until due
                overdue = 0
                while True:
                    now = time.monotonic()
                    # past due: still take what is queued (a stalled simulator must not
                    # take its nodes for silent), at most a tick's worth, then fire
                    if now >= due:
                        overdue += 1
                        if overdue > self._drain_max:
                            break
                    msg = self.bus.recv(max(due - now, 0.0))
                    if msg is None:
                        if now >= due:
                            break
                        continue
                    arrived = time.monotonic()
                    if self._is_boot_up(msg):
                        continue
                    t_s = max((arrived - t0) * scale, last_t_s)
                    last_t_s = t_s
                    decoded = self._log(msg, k - 1, t_s, True, result)
                    nid = self._node_of.get(msg.arbitration_id)
                    if nid is not None:
                        self.monitor.heard(nid, self._window)
                        self._heard_tick[nid] = max(k - 1, 0)
                        if nid in self.monitor.declared and decoded is not None:
                            self._rejoin(nid, k)
                    if decoded is None or msg.arbitration_id not in self._cmd_ids:
                        continue
                    nid = self._cmd_ids[msg.arbitration_id]
                    if decoded.signals["PowerSetpoint"] is not None:
                        power[pos[nid]] = float(decoded.signals["PowerSetpoint"])
                    got_cmd[nid].add(decoded.counter)
                    if nid in last_cmd_at:
                        self.report.nodes[nid].arrivals.append(arrived - last_cmd_at[nid])
                    last_cmd_at[nid] = arrived
                if k == n_ticks + 1:
                    self._account(k - 1, got_cmd, final=True)
                    break
                # ---------------------------------------------------- firing k
                fire = time.monotonic()
                late = fire - due > self.tick_wall / 2
                if late:
                    self.report.sim_late += 1
                # silence is counted in windows the simulator listened through on time
                # (a stalled simulator, or a stalled machine, does not make nodes lost)
                if k > 0 and not late and not prev_late:
                    self._window += 1
                prev_late = late
                if last_fire is not None:
                    self.report.sim_intervals.append(fire - last_fire)
                    # the plant advances over the measured wall interval
                    dt_h = (fire - last_fire) * scale / 3600.0
                    alive_prev = np.array([k - 1 < self.dead_from[nid] for nid in self.ids])
                    soc = step_held(soc, np.where(alive_prev, power, 0.0), dt_h, self.params)
                last_fire = fire
                if k > 0:
                    self._account(k - 1, got_cmd)
                    self._detect(k - 1)
                t_s = max((fire - t0) * scale, last_t_s)
                last_t_s = t_s
                t_h = k * self.dt_h
                t_act_h = (fire - t0) * scale / 3600.0
                alive = np.array([k < self.dead_from[nid] for nid in self.ids])
                for nid in self.ids:
                    if not alive[pos[nid]] and nid not in lost_reported:
                        lost_reported.add(nid)
                        if self.on_node_loss is not None and nid in self._scripted_loss:
                            self.on_node_loss(nid)  # a detected loss may still rejoin
                        if self.log is not None:
                            self.log.event(t_h, "node_loss", nid)
                power = np.where(alive, power, 0.0)
                load = self.loads(t_act_h)
                own = plant_frames(
                    self.codec, self.ids, soc, load, alive, k, self.period_ms,
                    functools.partial(self.meas_loss.drop, t_h),
                )  # fmt: skip
                for msg in own:
                    self.bus.send(msg)
                for msg in own:
                    self._log(msg, k, t_s, False, result)
                if self.log is not None:
                    self.log.truth(k, t_h, self.ids, soc, power, load, alive)
                result.ticks = k + 1
                if self.on_tick is not None:
                    self.on_tick(k)
                if self.progress is not None:
                    self.progress.update(t_h, result.frames)
                k += 1
        except KeyboardInterrupt:
            result.interrupted = True
        result.meas_lost = self.meas_loss.lost
        result.wall_s = time.perf_counter() - started
        if self.progress is not None:
            self.progress.close(max(result.ticks - 1, 0) * self.dt_h, result.frames)
        return result

    def _account(self, tick: int, got_cmd: dict[int, set], final: bool = False) -> None:
        """Classify each live node's Cmd of ``tick`` (counters seen in its window ``got_cmd``).

        On time: in its own window. Late: in the next window (decided one window later).
        Missed: in neither.
        """
        pending = self._pending
        for nid in self.ids:
            seen = got_cmd[nid]
            got_cmd[nid] = set()
            rec = self.report.nodes[nid]
            if nid in pending:  # the previous tick's Cmd, looked for in this window
                if pending.pop(nid) in seen:
                    rec.late += 1
                else:
                    rec.missed += 1
            if tick >= self.dead_from[nid]:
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
        if nid in self._scripted_loss:
            return
        self.rejoins += 1
        if self.log is not None:
            self.log.event(tick * self.dt_h, "node_rejoin", nid)

    def _detect(self, tick: int) -> None:
        watched = [nid for nid in self.ids if tick < self.dead_from[nid]]
        for nid in self.monitor.lost(self._window, watched):
            lost = LostNode(nid, tick, tick * self.dt_h, self._heard_tick[nid])
            self.lost_nodes.append(lost)
            # reported only: in real time a stalled node (or machine) is silent too, and the
            # plant keeps its last set-point and measuring it (a converter holds its
            # reference); it is taken back when heard again (node_rejoin)
            if self.log is not None:
                self.log.event(
                    lost.t_h,
                    HEARTBEAT_LOSS,
                    nid,
                    last_heard_tick=lost.last_heard,
                    silence_ticks=self.monitor.silence_ticks,
                    t_silent_h=(0 if lost.last_heard is None else lost.last_heard + 1) * self.dt_h,
                )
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


def run_realtime_inprocess(
    scenario,
    log_path: str,
    options: RealtimeOptions,
    *,
    interface: str = "virtual",
    channel: str | None = None,
    estimator: str | None = None,
    progress: bool = False,
    bus_kwargs: dict | None = None,
    settle_s: float = 0.2,
):
    """Real time with every node a thread of this process, each its own bus."""
    from bms_node.node import BmsNode, NodeConfig
    from bus_sim.channels import run_channels
    from bus_sim.inloop import open_bus
    from bus_sim.processes import ProcessRunResult
    from bus_sim.progress import Progress

    bus_kwargs = dict(bus_kwargs or {})
    channel, transport = run_channels(interface, channel)  # logged name, bus channel
    kind = estimator or scenario.estimator.kind
    with ExitStack() as stack:
        sim_bus = open_bus(interface, transport, **bus_kwargs)
        stack.callback(sim_bus.shutdown)
        agents: dict[int, RealtimeAgent] = {}
        for nid in scenario.node_ids:
            bus = open_bus(interface, transport, **bus_kwargs)
            stack.callback(bus.shutdown)
            node = BmsNode(NodeConfig.from_scenario(scenario, nid, kind))
            agents[nid] = RealtimeAgent(node, bus, options.cycle_s, options.time_scale)
            stack.callback(agents[nid].stop)
        log = RunLog(
            log_path,
            scenario,
            {
                "interface": interface,
                "channel": channel,
                "mode": "realtime",
                "estimator": kind,
                "period_s": scenario.timing.period_s,
                "time_scale": options.time_scale,
                "cycle_ms": options.cycle_s * 1e3,
            },
        )
        stack.callback(log.close)
        switch = sys.getswitchinterval()
        sys.setswitchinterval(REALTIME_SWITCH_S)  # threads wait for the GIL 0.5 ms, not 5
        stack.callback(sys.setswitchinterval, switch)
        for agent in agents.values():
            agent.start()
        time.sleep(settle_s)  # the threads are receiving before the first Sync
        master = RealtimeMaster(
            scenario,
            sim_bus,
            options,
            log=log,
            channel=channel,
            progress=Progress(scenario.timing.duration_h, scenario.name) if progress else None,
            on_node_loss=lambda nid: agents[nid].stop(),
        )
        result = master.run()
        result.log_path = log_path
        for nid, agent in agents.items():
            agent.stop()
            master.report.nodes[nid].timer = agent.stats.as_dict()
            result.node_drops[nid] = agent.node.drops.copy()
        failed = {nid: a.error for nid, a in agents.items() if a.error is not None}
        if failed:
            nid, exc = next(iter(failed.items()))
            raise RunError(f"node {nid} failed: {type(exc).__name__}: {exc}") from exc
        return ProcessRunResult(
            result=result,
            nodes=[],
            lost=master.lost_nodes,
            interface=interface,
            channel=channel,
            realtime=master.report,
        )


def fill_missed(trace, events) -> object:
    """A real-time log's trace with the liveness of the simulator's rule, not of one window.

    In lockstep a node is live at tick k when its Cmd(k) is in the log. In real time a Cmd
    frame may be late or missed (it is counted as such) while the node is still on the bus;
    taking such a node out of the averages for one window would make the averages jump. Here
    a node is live from its first Cmd until it is declared lost (``heartbeat_loss``, from the
    tick after it was last heard) and again after a ``node_rejoin``; in a window without its
    Cmd its set-point is held (the plant held it too), as its estimates already are.
    """
    import dataclasses

    t = trace.t
    alive = trace.alive.copy()
    power = trace.power.copy()
    pos = {nid: i for i, nid in enumerate(trace.node_ids)}
    down = np.zeros_like(alive)
    for i in range(alive.shape[1]):
        seen = np.flatnonzero(trace.alive[:, i])
        if seen.size == 0:
            continue
        live = np.zeros(len(t), dtype=bool)
        live[seen[0] :] = True
        alive[:, i] = live
    spans: dict[int, list[list[float]]] = {}
    for rec in sorted(events, key=lambda r: r["t_h"]):
        nid = rec.get("node")
        if nid not in pos:
            continue
        if rec["kind"] == HEARTBEAT_LOSS:
            start = float(rec.get("detail", {}).get("t_silent_h", rec["t_h"]))
            spans.setdefault(nid, []).append([start, math.inf])
        elif rec["kind"] == "node_rejoin":
            for span in spans.get(nid, []):
                span[1] = min(span[1], float(rec["t_h"]))
        elif rec["kind"] == "node_loss":
            spans.setdefault(nid, []).append([float(rec["t_h"]), math.inf])
    for nid, intervals in spans.items():
        for start, end in intervals:
            down[:, pos[nid]] |= (t >= start - 1e-12) & (t < end - 1e-12)
    alive &= ~down
    for i in range(alive.shape[1]):
        for r in range(1, len(t)):
            if alive[r, i] and not trace.alive[r, i]:
                power[r, i] = power[r - 1, i]
    return dataclasses.replace(trace, alive=alive, power=np.where(alive, power, 0.0))


def realtime_metrics(path: str):
    """``(LoggedRun, Metrics)`` of a real-time log: :func:`fill_missed`, detected losses."""
    from bus_sim.liveness import with_detected_losses
    from bus_sim.log_trace import load_run
    from bus_sim.mcap_can import iter_json
    from bus_sim.metrics import compute
    from bus_sim.runlog import EVENTS_TOPIC

    logged = load_run(path)
    events = [rec for _, _, rec in iter_json(path, EVENTS_TOPIC)]
    losses = [rec for rec in events if rec.get("kind") == HEARTBEAT_LOSS]
    trace = fill_missed(logged.trace, events)
    logged.trace = trace
    return logged, compute(trace, with_detected_losses(logged.scenario, losses))
