"""The bus simulator in lockstep mode: owner of the plant and the clock.

Per tick k (t_k = k * period, hours):

1. for every live node, send its ``Meas(k)`` frame (SoC E_i, load D_i), then ``Sync(k)``;
2. receive until the ``Cmd(k)`` frame of every live node is in, waiting at most
   ``reply_timeout_s`` of wall time (a node that misses it is counted in ``timeouts`` and its
   last set-point is held, as a real converter holds its last reference);
3. apply the set-points P_i and advance the plant with the zero-order hold
   (:func:`bus_sim.plant.step_held`).

Determinism: every frame of a tick is logged in a canonical order, whatever the thread or
process scheduling: the simulator's own frames in the order it sent them, then the nodes'
frames by arbitration id (the order CAN arbitration gives frames queued at once), each node's
frames in the order it sent them. Frame timestamps are simulated time: t_k plus the wire time
of the frames before it in the tick (worst-case bit stuffing at the scenario's bitrate). Two runs
of a scenario therefore give identical logs.

Faults applied here: ``node_loss`` -- at the first tick at or after its time the node is
stopped (``on_node_loss`` callback: the in-process runner stops its agent, the multi-process
runner kills nothing but stops expecting it), it gets no Meas frames, supplies no power and its
load leaves the network. ``frame_loss`` -- see :mod:`bus_sim.faults`: Meas frames the
simulator does not send (and, through the node agents' hook, frames a node does not receive).
``babble`` and ``spoof`` -- :class:`bus_sim.faults.SimFaults`: frames sent at the start of
the tick, after the ``inject`` frames and before the Meas frames (the other kinds act in the
nodes, :class:`bus_sim.faults.NodeFaults`). Every fault window is logged as a ``/sim/events``
event at its start (``phase`` "start") and its end ("end").

Injection: ``inject(tick)`` may return extra frames (e.g. garbage) to send at the start of the
tick, before its Meas frames; they are sent, checked, counted and logged like the simulator's
own frames, so the canonical log order holds. Sending them first keeps the nodes' receive
order deterministic: every node frame of the previous tick is queued before them.
"""

from __future__ import annotations

import functools
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np

from bms_node.codec import Codec, get_codec
from bms_node.errors import DecodeError
from bus_sim.busload import frame_bits
from bus_sim.faults import MeasLoss, SimFaults
from bus_sim.loads import LoadSet
from bus_sim.plant import PlantParams, step_held
from bus_sim.progress import Progress
from bus_sim.reference import loss_times
from bus_sim.runlog import RunLog


@dataclass
class BusRunResult:
    ticks: int
    frames: int
    wall_s: float
    frame_counts: Counter = field(default_factory=Counter)  # by message kind
    drops: Counter = field(default_factory=Counter)  # frames the simulator could not decode
    timeouts: int = 0  # (tick, node) pairs whose Cmd did not arrive in time
    log_path: str | None = None
    interrupted: bool = False
    meas_lost: int = 0  # Meas frames the simulator did not send (frame_loss)
    injected: int = 0  # frames sent by the ``inject`` hook
    node_drops: dict = field(default_factory=dict)  # node id -> Counter of its checker drops
    node_lost: dict = field(default_factory=dict)  # node id -> frames lost on receive
    node_faults: dict = field(default_factory=dict)  # node id -> its bus_sim.faults.NodeFaults
    fault_frames: Counter = field(default_factory=Counter)  # babble/spoof frames sent, by kind


def plant_frames(
    codec: Codec,
    ids: list[int],
    soc: np.ndarray,
    load: np.ndarray,
    alive: np.ndarray,
    tick: int,
    period_ms: int,
    lost: Callable[[int], bool],
) -> list[can.Message]:
    """One tick's frames from the plant: Meas(tick) of every live node (unless ``lost``
    says the frame is lost), then Sync(tick)."""
    frames = [
        codec.encode("Meas", nid, {"SoC": float(soc[i]), "Load": float(load[i])}, counter=tick)
        for i, nid in enumerate(ids)
        if alive[i] and not lost(nid)
    ]
    frames.append(codec.encode("Sync", None, {"Tick": tick % 2**32, "PeriodMs": period_ms}))
    return frames


class LockstepMaster:
    """Runs ``scenario``'s plant against the nodes on ``bus``; see the module docstring."""

    def __init__(
        self,
        scenario,
        bus: can.BusABC,
        log: RunLog | None = None,
        codec: Codec | None = None,
        channel: str = "can0",
        reply_timeout_s: float = 5.0,
        on_node_loss: Callable[[int], None] | None = None,
        progress: Progress | None = None,
        inject: Callable[[int], list[can.Message]] | None = None,
    ) -> None:
        self.inject = inject
        self.meas_loss = MeasLoss(scenario)
        self.sim_faults = SimFaults(scenario)
        self.scenario = scenario
        self.bus = bus
        self.log = log
        self.codec = codec or get_codec()
        self.channel = channel
        self.reply_timeout_s = reply_timeout_s
        self.on_node_loss = on_node_loss
        self.progress = progress
        self.checker = self.codec.checker()
        timing = scenario.timing
        self.dt_h = timing.period_h
        self.period_ms = int(round(timing.period_s * 1000))
        self.ids = scenario.node_ids
        self.loads = LoadSet(scenario.nodes)
        self.params = PlantParams()
        lost = loss_times(scenario)
        self.dead_from = {
            nid: (math.inf if math.isinf(t) else math.ceil(t / self.dt_h - 1e-9))
            for nid, t in zip(self.ids, lost)
        }
        self._cmd_ids = {self.codec.frame_id("Cmd", nid): nid for nid in self.ids}
        self._heartbeat_ids = {self.codec.frame_id("Heartbeat", nid) for nid in self.ids}
        self._bit_s = 1.0 / timing.bitrate
        self._frame_s = frame_bits(8) * self._bit_s

    def run(self) -> BusRunResult:
        sc = self.scenario
        n = sc.n
        soc = np.array([node.soc0 for node in sc.nodes], dtype=float)
        power = np.zeros(n)
        pos = {nid: i for i, nid in enumerate(self.ids)}
        result = BusRunResult(ticks=0, frames=0, wall_s=0.0)
        started = time.perf_counter()
        lost_reported: set[int] = set()
        n_ticks = sc.timing.n_ticks
        try:
            for k in range(n_ticks + 1):
                t_h = k * self.dt_h
                alive = np.array([k < self.dead_from[nid] for nid in self.ids])
                for nid in self.ids:
                    if not alive[pos[nid]] and nid not in lost_reported:
                        lost_reported.add(nid)
                        if self.on_node_loss is not None:
                            self.on_node_loss(nid)
                        if self.log is not None:
                            self.log.event(t_h, "node_loss", nid)
                self._fault_events(k, t_h)
                load = self.loads(t_h)
                own = list(self.inject(k)) if self.inject is not None else []
                result.injected += len(own)
                if self.sim_faults:
                    own += self.sim_faults.frames(k)
                own += plant_frames(
                    self.codec, self.ids, soc, load, alive, k, self.period_ms,
                    functools.partial(self.meas_loss.drop, t_h),
                )  # fmt: skip
                for msg in own:
                    self.bus.send(msg)
                replies = self._collect(k, {nid for nid in self.ids if alive[pos[nid]]}, result)
                if self.sim_faults:
                    self.sim_faults.observe(replies)
                commands = self._log_tick(k, t_h, own, replies, result)
                for nid, p in commands.items():
                    power[pos[nid]] = p
                power = np.where(alive, power, 0.0)
                if self.log is not None:
                    self.log.truth(k, t_h, self.ids, soc, power, load, alive)
                soc = step_held(soc, power, self.dt_h, self.params)
                result.ticks = k + 1
                if self.progress is not None:
                    self.progress.update(t_h, result.frames)
        except KeyboardInterrupt:
            result.interrupted = True
        result.meas_lost = self.meas_loss.lost
        result.fault_frames = self.sim_faults.sent.copy()
        result.wall_s = time.perf_counter() - started
        if self.progress is not None:
            self.progress.close(max(result.ticks - 1, 0) * self.dt_h, result.frames)
        return result

    def _fault_events(self, k: int, t_h: float) -> None:
        """Log the start and end of every fault window other than node_loss (logged above)."""
        if self.log is None:
            return
        for f in self.scenario.faults:
            if f.kind == "node_loss":
                continue
            k0 = math.ceil(f.t_start_h / self.dt_h - 1e-9)
            k1 = None if f.t_end_h is None else math.ceil(f.t_end_h / self.dt_h - 1e-9)
            detail = {str(key): value for key, value in f.params.items()}
            if k == k0:
                self.log.event(t_h, f.kind, f.node, phase="start", t_end_h=f.t_end_h, **detail)
            if k == k1:
                self.log.event(t_h, f.kind, f.node, phase="end", **detail)

    def _collect(self, tick: int, pending: set[int], result: BusRunResult) -> list[can.Message]:
        """Receive until every pending node's Cmd arrived (or the wall-time deadline)."""
        replies: list[can.Message] = []
        deadline = time.monotonic() + self.reply_timeout_s
        cmd_ids = self._cmd_ids
        while pending:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                result.timeouts += len(pending)
                break
            msg = self.bus.recv(remaining)
            if msg is None:
                continue
            replies.append(msg)
            nid = cmd_ids.get(msg.arbitration_id)
            if nid is not None:
                pending.discard(nid)
        return replies

    def _is_boot_up(self, msg: can.Message) -> bool:
        """A node process's boot-up announcement: not part of the run, neither logged nor counted.

        (Node processes repeat it until their first Meas frame, so one may still arrive during
        tick 0; in-process nodes send none, and both logs stay the same.)
        """
        if msg.arbitration_id not in self._heartbeat_ids:
            return False
        try:
            return self.codec.decode(msg).signals["NodeState"] == 0
        except DecodeError:
            return False

    def _log_tick(
        self,
        tick: int,
        t_h: float,
        own: list[can.Message],
        replies: list[can.Message],
        result: BusRunResult,
    ) -> dict[int, float]:
        """Decode, count, timestamp and log one tick's frames; returns the decoded set-points."""
        replies = sorted(
            (m for m in replies if not self._is_boot_up(m)), key=lambda m: m.arbitration_id
        )  # stable: per-node order kept
        t_s = t_h * 3600.0
        commands: dict[int, float] = {}
        for idx, msg in enumerate(own + replies):
            msg.timestamp = t_s + idx * self._frame_s
            msg.channel = self.channel
            msg.is_rx = idx >= len(own)
            try:
                decoded = self.checker.check(msg)
            except DecodeError as exc:
                result.drops[exc.kind] += 1
                decoded = None
            if decoded is not None:
                result.frame_counts[decoded.kind] += 1
                if decoded.kind == "Cmd" and decoded.signals["PowerSetpoint"] is not None:
                    commands[decoded.node_id] = float(decoded.signals["PowerSetpoint"])
            result.frames += 1
            if self.log is not None:
                self.log.frame(msg, decoded, tick)
        return commands
