"""One BESS management node: frames in, frames out. No bus, no clock, no plant.

The node knows only what crosses the bus (docs/DESIGN.md section 2):

* its own ``Meas`` frame (SoC E_i and local proportional load D_i, from the plant),
* the ``Est`` frames of its neighbours (the scenario's graph decides whom it listens to;
  every other frame is ignored),
* ``Sync`` frames carrying the tick k and the period.

On ``Sync(k)`` it advances both estimators (power channel x = D_i, SoC channel x = E_i) over
[t_{k-1}, t_k] with the scalar step :class:`bms_node.lone.LoneStep` (bit for bit the numerical
kernel :func:`bms_node.kernel.integrate` as a batch of one, which ``NodeConfig.step = "kernel"``
runs instead; :class:`bms_node.group.NodeGroup` batches many nodes through the kernel, with
bit-identical results), holding its own last measurement and its neighbours' last received
estimates (those sent at tick k-1, summed in ascending neighbour id), forms
xhat_i(t_k) = z_i(t_k) + x_i(t_k), computes its set-point with
:func:`bms_node.allocation.allocate_one` and answers ``Est(k)``, every ``heartbeat_ticks``
ticks its ``Diag`` (max |xi| per channel since
the last one, funnel violations, dropped frames, live neighbours) and its CiA 301 ``Heartbeat``
(the NMT state), and ``Cmd(k)`` last (the bus simulator waits for the ``Cmd`` frames). The alive
counter numbers the node's transmission slots of each message (:mod:`dbc.e2e`): Est and
Cmd carry the tick (mod 16), Diag the tick // heartbeat_ticks, an event-triggered Est the
number of Est frames sent.

Neighbour liveness: a neighbour whose last estimate is ``silence_ticks`` or more ticks old is
dropped from the sum (counted in :attr:`BmsNode.neighbour_drops`); when its frames come back it
is taken in again (counted in :attr:`BmsNode.neighbour_rejoins`). This is the same rule the
reference runner's fixed-step mode applies, so both see the same information pattern.

Every frame addressed to the node (own Meas, neighbours' Est, Sync) goes through the E2E
checker; a bad frame is dropped and counted by reason (:attr:`BmsNode.drops`); Sync frames
also through the Sync acceptance rule (:mod:`dbc.syncrule`: a repeated Sync is never
answered twice, a jump ahead is adopted only when the next Sync confirms it, the first Sync is
answered at once but given up when two Syncs in a row agree on another timeline: the node then
starts again there, :meth:`BmsNode.restart_clock`). Estimates never
leave the node as NaN or inf: a non-finite result (which the bounded coupling should make
impossible) is counted as a funnel violation and replaced by the last finite value.

NMT (CiA 301, :mod:`dbc.nmt`): the node obeys the NMT commands on id 0x000 (start, stop,
enter pre-operational, reset node, reset communication; data ``[command, node id or 0]``).
Only an operational node steps and sends Est, Diag and Cmd; a stopped or pre-operational one
answers a Sync of a heartbeat tick with its heartbeat only (its NMT state). A reset clears the
node (:meth:`BmsNode.reset`) and, for a node that announces itself (:attr:`BmsNode.announce`, a
``bess-hil node`` process), queues its boot-up heartbeat; the ``reboot`` fault is delivered as a
reset node command by the node's bus layer. A neighbour's boot-up heartbeat is counted
(:attr:`BmsNode.neighbour_boot_ups`). The simulator's end of the run (``RunEnd``, id 0x6A0,
:data:`dbc.layout.RUN_END`) is recorded (:attr:`BmsNode.run_end`, :attr:`BmsNode.run_ends`:
a ``bess-hil node`` process exits on it); a node that stays for the next run
(:attr:`BmsNode.stay`) is reset and held pre-operational, its boot-up announced.

Event-triggered Est (``[communication] est = "event"``, :mod:`bms_node.trigger`,
docs/event_triggered.md): the Est goes out only when the trigger fires, its alive counter
counts Est frames, the node couples on its own last-sent values (:attr:`BmsNode.sent`) against
its neighbours' held ones, listens to its neighbours' Heartbeats (a neighbour is live while
heard within :func:`bms_node.trigger.liveness_ticks`; with SecOC on, ``NodeConfig.authenticated``,
only its authenticated Est counts: a Heartbeat has no MAC) and sends Diag and Heartbeat
staggered by node id. A periodic node is unchanged, byte for byte.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import can

from bms_node.allocation import allocate_one, mode_one
from bms_node.batch import KernelSpec, NeighbourState, SyncBatch, SyncStep
from bms_node.config import make_pair
from bms_node.kernel import MS_PER_HOUR, step_times
from bms_node.lone import LoneStep, supports
from bms_node.soc_estimator import SocEstimator, SocEstimatorConfig
from bms_node.trigger import (
    PERIODIC,
    Communication,
    as_sent,
    heartbeat_due,
    liveness_ticks,
    should_send,
)
from dbc.codec import Decoded, DropReason, FrameChecker, get_codec
from dbc.errors import DecodeError
from dbc.layout import RUN_END_ID
from dbc.nmt import NMT_ID, Nmt, NmtState, parse_command
from dbc.syncrule import SyncRule

#: Signal ranges the node saturates to before encoding (the codec refuses out-of-range values).
ESTIMATE_LIMIT = 5.0
MAX_XI_LIMIT = 4.094
NMT_OPERATIONAL = int(NmtState.OPERATIONAL)
NMT_BOOT_UP = int(NmtState.BOOT_UP)
#: Drop reason of a frame whose needed signal is "not available" (all-ones raw value).
SNA_VALUE = "sna_value"
#: How a lone node integrates its step (:attr:`NodeConfig.step`): "scalar", the plain-float
#: step of :mod:`bms_node.lone`, or "kernel", :func:`bms_node.kernel.integrate` as a batch of
#: one; the two agree bit for bit (tests/test_lone.py), the scalar one is several times faster.
STEPS = ("scalar", "kernel")


class EstimatorSection(Protocol):
    """A scenario's estimator section as the node reads it (:func:`bms_node.config.make_pair`
    reads the gains; an ``on_escape`` attribute, if any, chooses ``"reopen"`` or ``"saturate"``):
    :class:`hil_scenarios.model.EstimatorSpec` is one."""

    @property
    def kind(self) -> str: ...


class RatedNode(Protocol):
    """One node of a scenario: its id and rating (1/h)."""

    @property
    def id(self) -> int: ...
    @property
    def rating(self) -> float: ...


class TimingSection(Protocol):
    """A scenario's timing: sub-steps per tick, silence limit (ticks), Sync period (s)."""

    @property
    def substeps(self) -> int: ...
    @property
    def silence_ticks(self) -> int: ...
    @property
    def period_s(self) -> float: ...


class SecuritySection(Protocol):
    """A scenario's security section: the resilient rule's trim per side (an ``on`` attribute,
    if any, says a SecOC profile is on)."""

    @property
    def resilient_f(self) -> int: ...


class ScenarioView(Protocol):
    """What :meth:`NodeConfig.from_scenario` and :meth:`bms_node.group.NodeGroup.from_scenario`
    read of a scenario, so that the node package needs no scenario model:
    :class:`hil_scenarios.model.Scenario` is one (a ``communication`` attribute, if any, is the
    :class:`bms_node.trigger.Communication`; default periodic)."""

    @property
    def nodes(self) -> Sequence[RatedNode]: ...
    @property
    def node_ids(self) -> list[int]: ...
    @property
    def estimator(self) -> EstimatorSection: ...
    @property
    def a1(self) -> float: ...
    @property
    def a2(self) -> float: ...
    @property
    def timing(self) -> TimingSection: ...
    @property
    def security(self) -> SecuritySection: ...
    def neighbours(self, node_id: int) -> list[int]: ...


@dataclass
class NodeConfig:
    """What a node needs of the scenario: its id, neighbours, gains and limits.

    Units: SoC fractions, proportional power 1/h.
    """

    node_id: int
    neighbours: tuple[int, ...]
    estimator: EstimatorSection  # e.g. hil_scenarios.model.EstimatorSpec
    kind: str
    a1: float
    a2: float
    rating: float
    substeps: int
    silence_ticks: int = 3
    heartbeat_ticks: int = 10
    trim_f: int = 0  # W-MSR-style resilient rule: neighbour values trimmed per side (wmsr.py)
    communication: Communication = PERIODIC  # periodic or event-triggered Est
    #: a SecOC profile is on: neighbour liveness rests on authenticated frames only (event
    #: mode: the Est, not the Heartbeat, which has no MAC; bms_node.trigger.liveness_ticks)
    authenticated: bool = False
    period_ms: float | None = None  # the scenario's Sync period (None: the first Sync's)
    #: a lone node's estimator step (:data:`STEPS`; a NodeGroup always runs the kernel)
    step: str = "scalar"
    #: ``[sensors]`` on: the node estimates its own SoC from its Sense frames
    #: (bms_node/soc_estimator.py) and sends it in its Soc frame (None: Meas's SoC is taken)
    soc_estimator: SocEstimatorConfig | None = None

    @classmethod
    def from_scenario(
        cls, scenario: ScenarioView, node_id: int, kind: str | None = None
    ) -> NodeConfig:
        spec = next(n for n in scenario.nodes if n.id == node_id)
        return cls(
            node_id=node_id,
            neighbours=tuple(scenario.neighbours(node_id)),
            estimator=scenario.estimator,
            kind=kind or scenario.estimator.kind,
            a1=scenario.a1,
            a2=scenario.a2,
            rating=spec.rating,
            substeps=scenario.timing.substeps,
            silence_ticks=scenario.timing.silence_ticks,
            trim_f=scenario.security.resilient_f,
            communication=getattr(scenario, "communication", PERIODIC),
            authenticated=bool(getattr(scenario.security, "on", False)),
            period_ms=round(scenario.timing.period_s * 1000),
            soc_estimator=SocEstimatorConfig.from_scenario(scenario, node_id),
        )


@dataclass
class _Neighbour(NeighbourState):
    """A neighbour as the node knows it: what its integration holds of it
    (:class:`bms_node.batch.NeighbourState`: last received estimates, the edge's funnel) and
    its liveness."""

    tick: int | None = None  # tick during which its last Est frame arrived
    live: bool = False
    ever_live: bool = False
    valued: bool = False  # an Est of it was taken in (event mode: a Heartbeat alone is not)


@dataclass
class Violation:
    tick: int
    channel: str
    neighbour: int
    value: float


class NodeCodec(Protocol):
    """What a node needs of its codec: a :class:`dbc.codec.Codec`, or a wrapper of one (a node
    group's shared decoder, :class:`bms_node.group.SharedDecode`)."""

    def frame_id(self, kind: str, node_id: int | None = None) -> int: ...
    def encode(
        self,
        kind: str,
        node_id: int | None,
        signals: Mapping[str, Any],
        counter: int = 0,
        timestamp: float = 0.0,
    ) -> can.Message: ...
    def decode(self, msg: can.Message) -> Decoded: ...
    def checker(self, max_delta: int = 3) -> FrameChecker: ...


@dataclass
class BmsNode:
    config: NodeConfig
    codec: NodeCodec = field(default_factory=get_codec)

    def __post_init__(self) -> None:
        cfg = self.config
        self.est_power, self.est_soc = make_pair(cfg.estimator, cfg.kind)
        self.sub_power = self.est_power.substeps_for(cfg.substeps)
        self.sub_soc = self.est_soc.substeps_for(cfg.substeps)
        self.checker = self.codec.checker()
        #: largest |xi| per channel (power, soc) over every sub-step the node integrated in
        #: the whole run: the quantity its Diag frames report interval by interval, never
        #: reset (neither at a Diag nor by a reboot, :meth:`reset`)
        self.run_max_xi = [0.0, 0.0]
        self._guard_syncs()
        self.node_id = cfg.node_id
        #: frame id -> what it is: "nmt", "sync", "meas", "heartbeat" or a neighbour's id (Est)
        self._ids: dict[int, str | int] = {
            NMT_ID: "nmt",
            self.codec.frame_id("Sync"): "sync",
            self.codec.frame_id("Meas", cfg.node_id): "meas",
        }
        for j in cfg.neighbours:
            self._ids[self.codec.frame_id("Est", j)] = j
        #: the node's own SoC estimate (``[sensors]`` on), from its Sense frames
        self.own_soc = None if cfg.soc_estimator is None else SocEstimator(cfg.soc_estimator)
        if self.own_soc is not None:
            self._ids[self.codec.frame_id("Sense", cfg.node_id)] = "sense"
        self._init_nmt()
        # event-triggered Est (bms_node.trigger): neighbours' Heartbeats say they are alive,
        # unless SecOC is on (a Heartbeat has no MAC: then only the authenticated Est does)
        self.comm = cfg.communication
        self.event = self.comm.event
        self._heartbeat_of = {}
        if self.event and not cfg.authenticated:
            self._heartbeat_of = {self.codec.frame_id("Heartbeat", j): j for j in cfg.neighbours}
            self._ids.update(dict.fromkeys(self._heartbeat_of, "heartbeat"))
        self.silence_limit = liveness_ticks(
            self.comm, cfg.silence_ticks, cfg.heartbeat_ticks, cfg.authenticated
        )
        # ascending id: the kernel's summation order
        self.neighbours: dict[int, _Neighbour] = {j: _Neighbour() for j in sorted(cfg.neighbours)}
        self.reopen = getattr(cfg.estimator, "on_escape", "reopen") == "reopen"
        #: what the node's integration shares with the others of a batch (bms_node.batch)
        self.kernel = KernelSpec(
            (self.est_power, self.est_soc),
            (self.sub_power, self.sub_soc),
            self.reopen,
            cfg.trim_f,
            self.event,
        )
        if cfg.step not in STEPS:
            raise ValueError(f"step {cfg.step!r}: one of {', '.join(STEPS)}")
        #: a lone step in plain floats (bms_node/lone.py) when the estimators allow it
        self.scalar_step = (
            LoneStep(self.kernel) if cfg.step == "scalar" and supports(self.kernel) else None
        )
        # nodes whose kernel_key is equal may be integrated in one kernel call (same kernel)
        self.kernel_key = (
            repr(self.est_power),
            repr(self.est_soc),
            self.sub_power,
            self.sub_soc,
            self.reopen,
            cfg.trim_f,
            self.event,
        )
        self.reset()

    # ----------------------------------------------------------------------------- state
    def reset(self) -> None:
        """Boot state: z = 0, nothing measured or heard (a reboot calls this)."""
        self.z_power = 0.0
        self.z_soc = 0.0
        self.load: float | None = None  # last measured D_i
        self.soc: float | None = None  # last measured E_i (with sensors: own estimate)
        self.sensed: tuple[float, float] | None = None  # last Sense (voltage V, current A)
        self.soc_tick: int | None = None  # tick of the own estimate's last update
        own: SocEstimator | None = getattr(self, "own_soc", None)
        if own is not None:
            own.reset()
        self.x_prev_power = 0.0
        self.x_prev_soc = 0.0
        self.last_tick: int | None = None
        self.phat = 0.0
        self.ehat = 0.0
        self.power = 0.0
        # largest |xi| per channel since the last Diag frame
        self.max_xi_since_heartbeat = {"power": 0.0, "soc": 0.0}
        self.max_xi = 0.0
        self.violations: list[Violation] = []
        self.neighbour_drops = 0
        self.neighbour_rejoins = 0
        self.checker.reset()
        self._early: dict[int, tuple[float, float]] = {}  # neighbour Est ahead of our Sync
        self.reset_trigger()
        for nb in self.neighbours.values():
            nb.tick, nb.live, nb.ever_live, nb.valued = None, False, False, False
            nb.widen_power = nb.widen_soc = (0.0, 0.0)

    def reset_trigger(self) -> None:
        """Event mode: nothing sent yet (the first Sync answered sends an Est)."""
        self.sent = (0.0, 0.0)  # own last-sent (Phat, Ehat), as the neighbours decode them
        self.sent_tick: int | None = None
        self.est_frames = 0  # Est frames sent: the alive counter of event mode
        self.est_sent_now = False  # the last tick's answer had an Est
        self.step_xi = (0.0, 0.0)  # largest coupled |xi| per channel of the last step

    def _guard_syncs(self) -> None:
        """Sync frames are judged by the Sync acceptance rule with the scenario's period
        (dbc/syncrule.py): a repeated, older or unconfirmed jump-ahead Sync is dropped
        and counted by reason, so the node never answers a Sync twice and no single forged
        Sync moves its clock for good (a forged first Sync is answered once, then given up
        for the real timeline: :meth:`restart_clock`)."""
        self.checker.sync_rule = SyncRule(self.config.period_ms)

    def restart_clock(self, tick: int) -> None:
        """The Sync rule gave up the node's provisional timeline (that of its first Sync, not
        yet confirmed by a second one: a forged first Sync) for the one Sync ``tick`` has just
        confirmed (dbc/syncrule.py, ``SyncRule.restarted``): the node answers ``tick`` as
        its first Sync, integrating nothing over the gap from the dropped timeline's last tick;
        the ticks it heard its neighbours (and, event mode, sent its Est) at keep their age on
        the new timeline (the dropped timeline's last tick counts as ``tick - 1``)."""
        old, self.last_tick = self.last_tick, None
        if old is None:
            return
        shift = tick - 1 - old
        for nb in self.neighbours.values():
            if nb.tick is not None:
                nb.tick += shift
        if self.sent_tick is not None:
            self.sent_tick += shift

    @property
    def drops(self) -> Counter[str]:
        return self.checker.drops

    @property
    def frame_ids(self) -> frozenset[int]:
        """The frame ids this node listens to: Sync, its own Meas, its neighbours' Est."""
        return frozenset(self._ids)

    @property
    def listen_ids(self) -> frozenset[int]:
        """Every frame id a node of its own (a ``bess-hil node`` process) subscribes to: its
        :attr:`frame_ids`, its neighbours' heartbeats (their boot-ups are counted) and the
        simulator's end of the run."""
        return self.frame_ids | frozenset(self._beat_ids) | {RUN_END_ID}

    def wants(self, frame_id: int) -> bool:
        """True for the frames this node listens to (cheap pre-filter before decoding), its
        neighbours' heartbeats (their boot-ups are counted) and the end of the run."""
        return frame_id in self._ids or frame_id in self._beat_ids or frame_id == RUN_END_ID

    # ----------------------------------------------------------------------------- frames
    def on_frame(self, msg: can.Message) -> list[can.Message]:
        """Handle one received frame; returns the frames to send (empty unless it was Sync)."""
        sync = self.take(msg)
        out = [] if sync is None else self._on_sync(*sync)
        return self._nmt_frames(out) if self._nmt_out else out

    def take(self, msg: can.Message) -> tuple[int, float] | None:
        """Check and take in one received frame; an accepted Sync is returned as
        ``(tick, period_ms)`` for the caller to step the node with (:meth:`on_frame` does
        at once, :class:`bms_node.group.NodeGroup` for all its nodes together)."""
        who = self._ids.get(msg.arbitration_id)
        if who is None or msg.is_error_frame or msg.is_remote_frame:
            if who is None and msg.arbitration_id in self._beat_ids:
                self._on_neighbour_beat(msg)
            elif who is None and msg.arbitration_id == RUN_END_ID:
                self._on_run_end(msg)
            return None
        if who == "nmt":
            self._on_nmt(msg)  # an NMT command: state change or reset; nothing to step
            return None
        if not self.nmt.operational:
            self._not_operational(who, msg)
            return None
        if who == "heartbeat":
            self._on_heartbeat(msg)
            return None
        try:
            decoded = self.checker.check(msg)
        except DecodeError:
            return None  # counted by the checker
        sig = decoded.signals
        if who == "sync":
            tick = int(sig["Tick"])
            if self.checker.sync_rule.restarted:
                self.restart_clock(tick)  # a provisional first Sync given up for this one
            return tick, float(sig["PeriodMs"])
        if who == "sense":
            if sig["PackVoltage"] is None or sig["PackCurrent"] is None:
                self.checker.drops[SNA_VALUE] += 1
                return None
            self.sensed = (float(sig["PackVoltage"]), float(sig["PackCurrent"]))
            return None
        if who == "meas" and self.own_soc is not None:  # SoC is SNA: the node estimates it
            if sig["Load"] is None:
                self.checker.drops[SNA_VALUE] += 1
                return None
            self.load = float(sig["Load"])
            return None
        if who == "meas":
            if sig["SoC"] is None or sig["Load"] is None:
                self.checker.drops[SNA_VALUE] += 1
                return None
            self.soc, self.load = float(sig["SoC"]), float(sig["Load"])
            return None
        nb = self.neighbours[who]  # type: ignore[index]  # the rest: a neighbour's Est
        if sig["PowerEstimate"] is None or sig["SocEstimate"] is None:
            self.checker.drops[SNA_VALUE] += 1
            return None
        power, soc = float(sig["PowerEstimate"]), float(sig["SocEstimate"])
        nb.valued = True
        # (event mode: the counter counts frames, not ticks; its runs keep no Est early)
        if self.last_tick is None or (
            not self.event and decoded.counter == (self.last_tick + 1) & 0xF
        ):
            # Sent after a Sync this node has not handled yet (a bus that delivers the Sync to
            # the receivers one after another lets a fast neighbour's answer overtake it), or
            # heard before the node's first Sync: taken in after that Sync, so the node's
            # answers do not depend on the delivery order.
            self._early[who] = (power, soc)  # type: ignore[index]  # (who: its id)
            return None
        nb.power, nb.soc = power, soc
        nb.tick = self.last_tick
        return None

    def _on_heartbeat(self, msg: can.Message) -> None:
        """Event mode: a neighbour's Heartbeat says it is alive (its last Est is still held)."""
        try:
            self.checker.check(msg)
        except DecodeError:
            return  # counted by the checker
        self._on_neighbour_beat(msg)
        nb = self.neighbours[self._heartbeat_of[msg.arbitration_id]]
        if nb.valued and self.last_tick is not None:
            nb.tick = self.last_tick

    # ----------------------------------------------------------------------------- NMT
    def _init_nmt(self) -> None:
        """NMT state (self-starting by default), the boot-up announcement (off: a node in
        the simulator's process is started by it), the neighbours' heartbeat ids."""
        self.nmt = Nmt(auto_start=True)
        self.announce = False
        self.stay = False  # on the end of the run: wait for the next one (reset, held)
        self.run_end: tuple[int, int] | None = None  # (Tick, Reason) of the last RunEnd
        self.run_ends = 0  # RunEnd frames taken
        self.neighbour_boot_ups = 0
        self._nmt_out: list[can.Message] = []  # NMT frames to send with the next answer
        self._idle_tick: int | None = None  # last tick answered with a heartbeat only
        self._beat_ids = {self.codec.frame_id("Heartbeat", j): j for j in self.config.neighbours}

    def _on_nmt(self, msg: can.Message) -> None:
        """CANopen NMT command addressed to this node (or to all): see :mod:`dbc.nmt`."""
        cmd = parse_command(bytes(msg.data), self.node_id)
        if cmd is None:
            return
        before = self.nmt.state
        if self.nmt.command(cmd):
            self.reset()
            self.nmt.boot()
            self._idle_tick = None
            if self.announce:
                self._nmt_out.append(self.boot_frame())
        elif self.nmt.state != before and not self.nmt.operational:
            self._nmt_out.append(self.heartbeat())  # the master sees the new state at once

    def _on_run_end(self, msg: can.Message) -> None:
        """The simulator's end of the run (plain layout, DLC 8; with SecOC on, what the node's
        endpoint verified): recorded; a node that stays is reset and held for the next run's
        "start", its boot-up queued (then pre-operational heartbeats, bus_sim/cli/node_cmd.py)."""
        data = bytes(msg.data)
        if len(data) != 8 or msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return
        self.run_end = (int.from_bytes(data[:4], "little"), data[4])
        self.run_ends += 1
        if not self.stay:
            return  # the process ends: its counts stay as they were for its report
        self.reset()
        self.nmt.hold_for_start()
        self._idle_tick = None
        if self.announce:
            self._nmt_out.append(self.boot_frame())

    def _not_operational(self, who: object, msg: can.Message) -> None:
        """Stopped or pre-operational: only a Sync of a heartbeat tick is answered (with the
        heartbeat); Meas and Est frames are not taken in."""
        if who != "sync":
            return
        try:
            tick = int(self.checker.check(msg).signals["Tick"])
        except DecodeError:
            return  # counted by the checker
        if self.checker.sync_rule.restarted:
            self.restart_clock(tick)
        self._idle_heartbeat(tick)

    def _idle_heartbeat(self, tick: int) -> None:
        if tick % self.config.heartbeat_ticks == 0 and tick != self._idle_tick:
            self._idle_tick = tick
            self._nmt_out.append(self.heartbeat())

    def _nmt_frames(self, out: list[can.Message]) -> list[can.Message]:
        frames, self._nmt_out = self._nmt_out, []
        return frames + out

    def stop_self(self) -> list[can.Message]:
        """The node stops by itself (no Sync for its configured time, or its clock jumped: it
        was paused); returns its heartbeat (state stopped) when the state changed. The Sync
        sequence is forgotten: the next Sync it hears starts it anew."""
        if not self.nmt.stop_self():
            return []
        self.checker.reset("Sync")
        return [self.heartbeat()]

    def heartbeat(self) -> can.Message:
        """The CiA 301 heartbeat with the node's NMT state."""
        return self.codec.encode("Heartbeat", self.node_id, {"NodeState": int(self.nmt.state)})

    def _on_neighbour_beat(self, msg: can.Message) -> None:
        """A neighbour's boot-up heard while operational (its rejoin; the announcements
        before the run's start are not counted)."""
        if self.nmt.operational and len(msg.data) == 1 and msg.data[0] == NMT_BOOT_UP:
            self.neighbour_boot_ups += 1

    def step(
        self, tick: int, period_ms: float, heard: Iterable[int] = (), resume: bool = False
    ) -> list[can.Message]:
        """Step for ``tick`` without a Sync frame: a node on its own timer (real-time mode).

        heard   neighbours whose Est arrived since the last step: they count as heard at
                tick - 1, however late this step is (a late timer does not make live
                neighbours look silent)
        resume  the node computed nothing since its last step (a stalled timer): it resumes
                with one period's step from where it was, instead of integrating the whole gap
                with its neighbours' values held that long
        """
        if not self.nmt.operational:
            self._idle_heartbeat(tick)
            return self._nmt_frames([])
        self.prepare_step(tick, heard, resume)
        out = self._on_sync(tick, period_ms)
        return self._nmt_frames(out) if self._nmt_out else out

    def prepare_step(self, tick: int, heard: Iterable[int] = (), resume: bool = False) -> None:
        """The part of :meth:`step` before the Sync handling (see there)."""
        for j in heard:
            self.neighbours[j].tick = tick - 1
        if resume and self.last_tick is not None:
            self.last_tick = tick - 1

    def _active_neighbours(self, tick: int) -> list[tuple[int, NeighbourState]]:
        active: list[tuple[int, NeighbourState]] = []
        for j, nb in self.neighbours.items():
            fresh = nb.tick is not None and (tick - 1) - nb.tick < self.silence_limit
            if fresh and not nb.live:
                if nb.ever_live:
                    self.neighbour_rejoins += 1
                nb.live = nb.ever_live = True
            elif not fresh and nb.live:
                nb.live = False
                self.neighbour_drops += 1
            if nb.live:
                active.append((j, nb))
        return active

    def _on_sync(self, tick: int, period_ms: float) -> list[can.Message]:
        step = self.begin_sync(tick, period_ms)
        if step is None:
            return []
        if step.integrate:
            self.integrate(step)
        self.estimate(step)
        return self.end_sync(step, self.allocation())

    def integrate(self, step: SyncStep) -> None:
        """Integrate ``step`` (from :meth:`begin_sync`, ``integrate`` true) alone: the scalar
        step (:class:`bms_node.lone.LoneStep`) or a :class:`bms_node.batch.SyncBatch` of one
        (:attr:`NodeConfig.step`), which give the same result bit for bit."""
        if self.scalar_step is not None:
            self.scalar_step(step)
            return
        batch = SyncBatch(self.kernel)
        batch.add(step)
        batch.run()

    def allocation(self) -> float:
        """The set-point (1/h) from the current estimates and measured SoC
        (:func:`bms_node.allocation.allocate_one`, bit for bit the vectorised allocation)."""
        cfg, soc = self.config, self.soc
        assert soc is not None  # measured: begin_sync made the step
        return allocate_one(self.phat, self.ehat, soc, cfg.a1, cfg.a2, cfg.rating)

    # The three phases of a Sync, public for NodeGroup (which runs the kernel and the
    # allocation once for all its nodes between them): begin_sync, [SyncBatch of the steps
    # with ``integrate``], estimate, allocation, end_sync. BmsNode._on_sync is the batch of one.
    def begin_sync(self, tick: int, period_ms: float) -> SyncStep | None:
        """Neighbour liveness for ``tick`` and the step to integrate (with ``integrate``: to
        run in a :class:`bms_node.batch.SyncBatch` of :attr:`kernel` before :meth:`estimate`);
        ``None``: the node stays silent (nothing measured yet)."""
        if self.own_soc is not None:
            self._estimate_soc(tick, period_ms)
        if self.soc is None or self.load is None:
            return None  # nothing measured yet: stay silent until the plant has spoken
        active = self._active_neighbours(tick)
        self._period_ms = period_ms
        self.step_xi = (0.0, 0.0)
        last = self.last_tick
        if last is None or tick <= last:
            return SyncStep(tick, active)
        t0, dt = step_times(last, tick, period_ms)
        return SyncStep(
            tick,
            active,
            True,
            t0,
            dt,
            self.z_power,
            self.z_soc,
            self.x_prev_power,
            self.x_prev_soc,
            self.sent,
        )

    def _estimate_soc(self, tick: int, period_ms: float) -> None:
        """The own SoC estimate for ``tick`` from the last Sense (bms_node/soc_estimator.py):
        the measured current held over the ticks since its last update."""
        assert self.own_soc is not None
        if self.sensed is None or (self.soc_tick is not None and tick <= self.soc_tick):
            return
        ticks = 0 if self.soc_tick is None else tick - self.soc_tick
        self.soc = self.own_soc.update(*self.sensed, ticks * period_ms / 1000.0)
        self.soc_tick = tick

    def apply_kernel(self, step: SyncStep) -> None:
        """Take in the result of an integrated step (:meth:`bms_node.batch.SyncBatch.run`):
        the new z per channel, the largest |xi| over its edges per channel (power, soc), the
        edges that left the funnel, and per channel whether the integration was not finite
        (z kept). :meth:`estimate` calls it."""
        tick = step.tick
        self.step_xi = max_xi = step.max_xi
        xi_p, xi_e = max_xi
        peak, run = self.max_xi_since_heartbeat, self.run_max_xi
        if xi_p > peak["power"]:
            peak["power"] = xi_p
            if xi_p > run[0]:  # the run-long max is at least the interval's
                run[0] = xi_p
        if xi_e > peak["soc"]:
            peak["soc"] = xi_e
            if xi_e > run[1]:
                run[1] = xi_e
        for channel, j, value in step.escapes:
            self.violations.append(Violation(tick, channel, j, value))
        for channel, bad in zip(("power", "soc"), step.nonfinite):
            if bad:  # pragma: no cover - the bounded coupling keeps z finite
                self.violations.append(Violation(tick, channel, -1, math.inf))
        self.z_power, self.z_soc = step.z_power, step.z_soc

    def estimate(self, step: SyncStep) -> None:
        """The integrated step's result taken in (:meth:`apply_kernel`), xhat(t_k) = z(t_k) +
        x(t_k) from the new measurement; the tick is done."""
        if step.integrate:
            self.apply_kernel(step)
        load, soc = self.load, self.soc
        assert load is not None and soc is not None  # measured: begin_sync made the step
        self.last_tick = step.tick
        self.phat = self.z_power + load
        self.ehat = self.z_soc + soc
        self.x_prev_power, self.x_prev_soc = load, soc

    def end_sync(self, step: SyncStep, power: float) -> list[can.Message]:
        """The set-point ``power`` (from :meth:`allocation`) and the answer frames."""
        tick = step.tick
        self.power = power
        self.max_xi = max(self.max_xi, *self.max_xi_since_heartbeat.values())
        out = self._frames(tick, len(step.active))
        for who, (p, soc) in self._early.items():
            nb = self.neighbours[who]
            nb.power, nb.soc, nb.tick = p, soc, tick
        self._early.clear()
        return out

    def _trigger(self, tick: int) -> bool:
        """Event mode: does the node send its Est now (:func:`bms_node.trigger.should_send`)?
        If so its own last-sent values become those its neighbours will decode."""
        t = tick * (self._period_ms / MS_PER_HOUR)
        moved = (abs(self.phat - self.sent[0]), abs(self.ehat - self.sent[1]))
        rho = (self.est_power.funnel(t), self.est_soc.funnel(t))
        if not should_send(self.comm, tick, self.sent_tick, moved, rho, self.step_xi):
            return False
        self.sent = as_sent(self.codec, self.node_id, self.phat, self.ehat, ESTIMATE_LIMIT)
        self.sent_tick = tick
        self.est_frames += 1
        return True

    def boot_frame(self) -> can.Message:
        """CANopen boot-up message (CiA 301): the Heartbeat with NMT state BootUp (0).

        Sent by a node process when it starts, so the bus simulator knows it is there.
        """
        return self.codec.encode("Heartbeat", self.node_id, {"NodeState": NMT_BOOT_UP})

    def _frames(self, tick: int, n_active: int) -> list[can.Message]:
        codec, nid = self.codec, self.node_id
        lim = ESTIMATE_LIMIT
        out = []
        counter = tick
        if self.event:
            self.est_sent_now = self._trigger(tick)
            counter = self.est_frames - 1  # event mode: the alive counter counts Est frames
        if not self.event or self.est_sent_now:
            out.append(
                codec.encode(
                    "Est",
                    nid,
                    {
                        "PowerEstimate": min(max(self.phat, -lim), lim),
                        "SocEstimate": min(max(self.ehat, -lim), lim),
                    },
                    counter=counter,
                )
            )
        if heartbeat_due(self.comm, tick, nid, self.config.heartbeat_ticks):
            peak = self.max_xi_since_heartbeat
            out.append(
                codec.encode(
                    "Diag",
                    nid,
                    {
                        "MaxXiPower": min(peak["power"], MAX_XI_LIMIT),
                        "MaxXiSoc": min(peak["soc"], MAX_XI_LIMIT),
                        "FunnelViolations": min(len(self.violations), 255),
                        "DroppedFrames": min(sum(self.drops.values()), 65535),
                        "Neighbours": min(n_active, 15),
                    },
                    counter=tick // self.config.heartbeat_ticks,  # +1 per Diag
                )
            )
            out.append(codec.encode("Heartbeat", nid, {"NodeState": NMT_OPERATIONAL}))
            self.max_xi_since_heartbeat = {"power": 0.0, "soc": 0.0}
        if self.own_soc is not None and self.soc is not None:
            # the own estimate, reported before the Cmd (which ends the node's answer)
            soc = min(max(self.soc, 0.0), 1.0)
            rest = int(self.own_soc.rest)
            out.append(codec.encode("Soc", nid, {"SocMeasured": soc, "Rest": rest}, counter=tick))
        mode = mode_one(self.power)
        out.append(
            codec.encode(
                "Cmd",
                nid,
                {"PowerSetpoint": self.power, "Mode": mode},
                counter=tick,
            )
        )
        return out


__all__ = [
    "BmsNode",
    "DropReason",
    "EstimatorSection",
    "NodeCodec",
    "NodeConfig",
    "RatedNode",
    "ScenarioView",
    "SecuritySection",
    "TimingSection",
    "Violation",
]
