"""The tick engine: the one owner of the plant, the loads, the faults, frame accounting and the log.

A clock drives it (:mod:`bus_sim.core.lockstep`: the nodes answer every tick before the next;
:mod:`bus_sim.core.realtime`: the simulator and the nodes on their own wall-clock timers). Per
tick ``k`` (``t_k = k * period``, hours) the clock asks the engine to

1. :meth:`TickEngine.begin`: log the ``node_loss`` of nodes lost from this tick and the start and
   end of every other fault window (``/sim/events``, ``phase`` "start"/"end");
2. :meth:`TickEngine.send_tick`: send the tick's frames: the ``inject`` hook's frames first (a
   test's garbage, past the fault layer), then the simulator-side fault frames (babble, spoof:
   :class:`bus_sim.core.faultbus.SimFaultLayer`), then ``Meas(k)`` of every live node (unless
   frame_loss loses it in the layer) and ``Sync(k)``;
3. :meth:`TickEngine.account` every frame: checked (E2E), counted by kind or drop reason, logged
   (a valid frame of a node-ID not in the scenario is dropped as ``unknown_node``; a frame on
   the Sync id that is not the simulator's own Sync of the tick is a foreign Sync: counted,
   logged as an event and never taken as a tick); :meth:`TickEngine.command` takes a Cmd's
   set-point (clamped to the converter's rating and held until the node's next one, as a
   converter holds its reference; :meth:`TickEngine.hold_lost` applies the converters'
   watchdog: :mod:`bus_sim.core.plantguard`);
4. :meth:`TickEngine.truth` and :meth:`TickEngine.advance`: log the ground truth, advance the plant
   with the zero-order hold and the converters' SoC limits: the scenario's plant model
   (``[plant] model``, bus_sim/plant/models/: the ideal plant's
   :func:`bus_sim.plant.soc.step_limited`, or a physical one in its own sub-steps) through
   :class:`bus_sim.core.plantrun.PlantRun`.

Stale answers (node processes only, :attr:`bus_sim.core.nmt_master.NmtMaster.stop_lost`): a node
process paused while its Syncs queued answers them when it resumes. An answer (Est, Cmd, Diag,
operational Heartbeat) of a node the NMT master stopped or reset and that has not booted since,
and, in lockstep (:attr:`TickEngine.answer_ticks`), an Est (periodic) or Cmd whose alive counter
is not the tick's, is an answer to a stale Sync: dropped before it is logged or used, counted
(:attr:`bus_sim.core.result.BusRunResult.stale_answers`, and per node as the simulator's drop
reason ``stale_answer``) and a ``stale_answer`` event in ``/sim/events``. At the end
(:meth:`TickEngine.finish`) node processes are sent ``RunEnd`` (the NMT master's
:meth:`~bus_sim.core.nmt_master.NmtMaster.end_run`), not logged.

``node_loss``: from the first tick at or after its time the node gets no Meas frames, supplies no
power and its load leaves the network (its own bus, :class:`bus_sim.core.faultbus.NodeFaultLayer`,
stops passing its frames). The bus the engine is given is any python-can bus; the engine sends
and receives through a :class:`bus_sim.core.faultbus.FaultBus` over it.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable
from typing import TYPE_CHECKING

import can
import numpy as np

from bus_sim.core.bootup import RUN_COMPLETED, is_boot_up
from bus_sim.core.faultbus import FaultBus, SimFaultLayer
from bus_sim.core.liveness import HEARTBEAT_LOSS, LostNode
from bus_sim.core.nmt_master import NmtMaster
from bus_sim.core.plantguard import PlantGuard
from bus_sim.core.plantrun import PlantRun
from bus_sim.core.result import BusRunResult
from bus_sim.logs.runlog import RunLog
from bus_sim.plant.loads import LoadSet
from dbc.codec import Codec, Decoded, Decoder, DropReason, FrameChecker, get_codec
from dbc.errors import DecodeError
from dbc.nmt import NmtState

if TYPE_CHECKING:
    from bus_sim.core.secured import SecuredLayer

NMT_OPERATIONAL = int(NmtState.OPERATIONAL)
#: Event kind of a frame on the Sync id the simulator did not send.
FOREIGN_SYNC = "foreign_sync"
#: Event kind and drop reason of an answer to a stale Sync (module docstring).
STALE_ANSWER = "stale_answer"
#: The frames a node sends in answer to a Sync (Soc: with sensors only).
ANSWER_KINDS = ("Est", "Cmd", "Diag", "Heartbeat", "Soc")


def _sna(x: float) -> float | None:
    """A measured value as a frame carries it: NaN (a sensor ``dropout``) is SNA (None)."""
    return None if math.isnan(x) else float(x)


def plant_frames(
    codec: Codec,
    ids: list[int],
    soc: np.ndarray,
    load: np.ndarray,
    alive: np.ndarray,
    tick: int,
    period_ms: int,
    lost: Callable[[int], bool] | None = None,
) -> list[can.Message]:
    """One tick's frames from the plant: Meas(tick) of every live node (unless ``lost``
    says the frame is lost), then Sync(tick)."""
    frames = [
        codec.encode("Meas", nid, {"SoC": float(soc[i]), "Load": float(load[i])}, counter=tick)
        for i, nid in enumerate(ids)
        if alive[i] and (lost is None or not lost(nid))
    ]
    frames.append(codec.encode("Sync", None, {"Tick": tick % 2**32, "PeriodMs": period_ms}))
    return frames


class TickEngine:
    """The plant of ``scenario`` on ``bus``; see the module docstring."""

    def __init__(
        self,
        scenario,
        bus: can.BusABC,
        *,
        log: RunLog | None = None,
        codec: Decoder | None = None,
        channel: str = "can0",
        inject: Callable[[int], list[can.Message]] | None = None,
        security=None,
    ) -> None:
        self.scenario = scenario
        self.layer: SimFaultLayer | SecuredLayer = SimFaultLayer(scenario)
        self.security = security  # a bus_sim.core.secured.SecurityContext, or None
        self.secured: SecuredLayer | None = None  # the simulator's SecOC layer (security on)
        if security is not None:
            self.layer = self.secured = security.sim_layer(self.layer)
        self.bus = FaultBus(bus, self.layer, record=True, owns_bus=False)
        self.log = log
        self.codec: Codec = get_codec()  # encodes the plant's frames, knows the frame ids
        # decodes and checks the frames received (default the codec; a node group's shared
        # decoder: a frame the nodes took is not decoded again)
        self.decoder: Decoder = self.codec if codec is None else codec
        self.checker = FrameChecker(self.decoder)
        self.channel = channel
        self.inject = inject
        timing = scenario.timing
        self.dt_h = timing.period_h
        self.period_ms = int(round(timing.period_s * 1000))
        self.ids = list(scenario.node_ids)
        self.pos = {nid: i for i, nid in enumerate(self.ids)}
        self.loads: Callable[[float], np.ndarray] = LoadSet(scenario.nodes)
        self.dead_from = scenario.loss_ticks  # node -> first tick lost (math.inf: never)
        self.scripted_loss = {nid for nid, k in self.dead_from.items() if not math.isinf(k)}
        self.soc = np.array([node.soc0 for node in scenario.nodes], dtype=float)
        self.power = np.zeros(len(self.ids))
        self.result = BusRunResult(ticks=0, frames=0, wall_s=0.0)
        self.cmd_ids = {self.codec.frame_id("Cmd", nid): nid for nid in self.ids}
        self.node_of = {
            self.codec.frame_id(kind, nid): nid
            for nid in self.ids
            for kind in ("Cmd", "Est", "Diag", "Heartbeat")
        }
        self._init_sensors(scenario)
        self._loss_logged: set[int] = set()
        # every fault window but node_loss's (logged as the loss): ticks [k0, k1) of its spec
        self._windows = [s for s in scenario.fault_specs if s.kind != "node_loss"]
        self.sync_id = self.codec.frame_id("Sync")
        self._own_sync: bytes | None = None  # data of this tick's Sync, until it is accounted
        self._t_h = 0.0  # time of the tick under way (events of the plant guard)
        self.guard = PlantGuard(scenario, self._guard_event)
        self.plant = PlantRun(scenario, self.guard)  # the scenario's plant model and its state
        if self.plant.network is not None:  # [network]: each node measures its bus's load
            self.loads = self.plant.network.measured
        self._started = time.perf_counter()
        # NMT master: lost nodes stopped, stopped ones reset and started again (nmt_master.py)
        self.tick_now = 0
        self.tick_t_s = 0.0
        self.nmt = NmtMaster(self)
        # lockstep with node processes: an answer carries its Sync's tick (stale answers)
        self.answer_ticks = False
        self._stale_rx: set[int] = set()  # id() of received frames judged stale (recv)
        # ``watch(msg, tick, decoded, reason)``: told of every received frame accounted, with
        # its drop reason (None: taken); ``bess-hil sim --dut`` (bus_sim/conformance/)
        self.watch: Callable[[can.Message, int, Decoded | None, str | None], None] | None = None
        self._reason: str | None = None  # why _check dropped the last frame
        periodic = not getattr(getattr(scenario, "communication", None), "event", False)
        self._tick_kinds = ("Est", "Cmd") if periodic else ("Cmd",)

    def _init_sensors(self, scenario) -> None:
        """``[sensors]``: the BMS's sensors (bus_sim/plant/sensors.py) and the nodes' own SoC
        estimates as their Soc frames report them (NaN: none yet)."""
        self.sensors = None
        self.soc_measured = np.full(len(self.ids), np.nan)
        #: (max |soc_measured - soc| over the ticks, its tick, the last tick's error per node)
        self.soc_error: dict | None = None
        if getattr(scenario, "sensors", None) is None:
            return
        from bus_sim.faults.sensors import SensorFaults
        from bus_sim.plant.sensors import SensorSet

        self.sensors = SensorSet(scenario, SensorFaults(scenario))
        self.node_of.update({self.codec.frame_id("Soc", nid): nid for nid in self.ids})
        self.soc_error = {"max_abs": 0.0, "max_tick": None, "max_t_h": None, "final": None}

    def _sensor_frames(self, tick: int, load: np.ndarray, alive: np.ndarray) -> list[can.Message]:
        """With sensors: Meas(tick) with SoC = SNA and the measured load, then Sense(tick)
        (pack voltage and current at t_k with the set-points held since tick - 1), of every
        live node, then Sync(tick)."""
        assert self.sensors is not None
        out = self.plant.output(tick * self.dt_h, np.where(alive, self.power, 0.0))
        m = self.sensors.measure(tick, out.voltage, out.current, load)  # type: ignore[arg-type]
        c = self.codec
        frames = []
        for i, nid in enumerate(self.ids):
            if not alive[i]:
                continue
            d, v, a = _sna(m.load[i]), _sna(m.voltage[i]), _sna(m.current[i])
            frames.append(c.encode("Meas", nid, {"SoC": None, "Load": d}, counter=tick))
            frames.append(
                c.encode("Sense", nid, {"PackVoltage": v, "PackCurrent": a}, counter=tick)
            )
        frames.append(c.encode("Sync", None, {"Tick": tick % 2**32, "PeriodMs": self.period_ms}))
        return frames

    def _own_soc(self, decoded: Decoded) -> None:
        """A node's Soc frame: its own SoC estimate, for ``/sim/truth`` (``soc_measured``)."""
        i = self.pos.get(decoded.node_id)
        value = decoded.signals.get("SocMeasured")
        if i is not None and value is not None:
            self.soc_measured[i] = float(value)

    def _soc_error(self, tick: int) -> None:
        """The tick's |soc_measured - soc|, into the run's maximum and last value."""
        err = self.soc_measured - self.soc
        if self.soc_error is None or not np.isfinite(err).any():
            return
        worst = float(np.nanmax(np.abs(err)))
        if worst > self.soc_error["max_abs"]:
            self.soc_error.update(max_abs=worst, max_tick=tick, max_t_h=tick * self.dt_h)
        self.soc_error["final"] = {nid: float(e) for nid, e in zip(self.ids, err.tolist())}

    # ------------------------------------------------------------------ tick phases
    def start(self) -> None:
        """The run starts now (its wall time is counted from here)."""
        self._started = time.perf_counter()

    def alive(self, tick: int) -> np.ndarray:
        return np.array([tick < self.dead_from[nid] for nid in self.ids])

    def live(self, alive: np.ndarray) -> set[int]:
        """The ids of the nodes ``alive`` (a live mask) marks live."""
        return {nid for nid, on in zip(self.ids, alive.tolist()) if on}

    def begin(self, tick: int, t_h: float) -> np.ndarray:
        """Events of the tick's start (node losses, fault windows); returns the live mask."""
        self.tick_now, self.tick_t_s = tick, t_h * 3600.0
        self._stale_rx.clear()  # (every frame received was accounted in its tick)
        alive = self.alive(tick)
        self._t_h = t_h
        for nid in () if alive.all() else self.ids:
            if not alive[self.pos[nid]] and nid not in self._loss_logged:
                self._loss_logged.add(nid)
                if self.log is not None:
                    self.log.event(t_h, "node_loss", nid)
        if self.log is not None:
            for f in self._windows:
                if tick != f.k0 and tick != f.k1:
                    continue
                detail = {str(key): value for key, value in f.raw.items()}  # as written
                if tick == f.k0:
                    self.log.event(t_h, f.kind, f.node, phase="start", t_end_h=f.t_end_h, **detail)
                if tick == f.k1:
                    self.log.event(t_h, f.kind, f.node, phase="end", **detail)
        return alive

    def send_tick(self, tick: int, load: np.ndarray, alive: np.ndarray) -> list[can.Message]:
        """Send the tick's frames (see the module docstring); returns them as sent."""
        bus = self.bus
        if self.inject is not None:
            extra = list(self.inject(tick))
            self.result.injected += len(extra)
            for msg in extra:
                bus.send_unfaulted(msg)
        bus.start_tick(tick)
        if self.sensors is not None:
            frames = self._sensor_frames(tick, load, alive)
        else:
            frames = plant_frames(self.codec, self.ids, self.soc, load, alive, tick, self.period_ms)
        self._own_sync = bytes(frames[-1].data)
        for msg in frames:
            bus.send(msg)
        return bus.take_transmitted()

    def recv(self, timeout: float) -> can.Message | None:
        """The next frame from the bus that is part of the run (boot-ups are not; a node's NMT
        news go to the NMT master, bus_sim/core/nmt_master.py)."""
        msg = self.bus.recv(timeout)
        if msg is not None and (self.nmt.take(msg) or is_boot_up(self.codec, msg)):
            return None
        if msg is not None and self.nmt.stop_lost:
            # judged as it arrives: a boot-up later in the tick does not make it fresh
            nid = self.node_of.get(msg.arbitration_id)
            if nid is not None and (nid in self.nmt.stopped or nid in self.nmt.resetting):
                self._stale_rx.add(id(msg))
        return msg

    def stale_at_receipt(self, msg: can.Message) -> bool:
        """``msg`` came from a node the master had stopped or reset (not booted since): an
        answer to a stale Sync, no sign of life (the clocks' silence monitors skip it)."""
        return id(msg) in self._stale_rx

    def account(
        self, msg: can.Message, tick: int, t_s: float, is_rx: bool, channel: str | None = None
    ) -> Decoded | None:
        """Check, count and log one frame at simulated time ``t_s`` (s) on ``channel`` (default
        the engine's); returns it decoded."""
        if self.security is not None and not is_rx:
            assert self.secured is not None  # set with security in __init__
            plain = self.secured.own(msg)  # the plain frame; an attack frame as the plant checks it
            if plain is None:
                return None  # dropped by the simulator's SecOC endpoint (counted there)
            msg = plain
        msg.timestamp = t_s
        msg.channel = self.channel if channel is None else channel
        msg.is_rx = is_rx
        result = self.result
        self._reason = None
        decoded = self._check(msg, tick, t_s)
        if is_rx and self.nmt.stop_lost:
            stopped = id(msg) in self._stale_rx
            self._stale_rx.discard(id(msg))
            if decoded is not None and self._stale(decoded, tick, stopped):
                if self.watch is not None:
                    self.watch(msg, tick, None, STALE_ANSWER)
                return None  # not logged, not used
        if is_rx and self.watch is not None:
            self.watch(msg, tick, decoded, self._reason if decoded is None else None)
        if decoded is not None:
            result.frame_counts[decoded.kind] += 1
            if decoded.kind == "Soc" and is_rx:
                self._own_soc(decoded)
        result.frames += 1
        if self.log is not None:
            self.log.frame(msg, decoded, tick)
        return decoded

    def _check(self, msg: can.Message, tick: int, t_s: float) -> Decoded | None:
        """One frame checked before use: E2E and counter (the checker), a node-ID of the
        scenario, and on the Sync id the simulator's own Sync only; ``None``: dropped."""
        result = self.result
        if msg.arbitration_id == self.sync_id and not msg.is_extended_id:
            if bytes(msg.data) == self._own_sync and not (
                msg.is_error_frame or msg.is_remote_frame
            ):
                self._own_sync = None  # one per tick: a later copy is foreign
            else:
                self._foreign_sync(msg, tick, t_s)
                self._reason = FOREIGN_SYNC
                return None
        try:
            decoded = self.checker.check(msg)
        except DecodeError as exc:
            self._reason = exc.kind
            result.drops[exc.kind] += 1
            nid = None if msg.is_extended_id else self.node_of.get(msg.arbitration_id)
            if nid is not None:
                result.sim_node_drops.setdefault(nid, Counter())[exc.kind] += 1
            return None
        if decoded.node_id is not None and decoded.node_id not in self.pos:
            self._reason = DropReason.UNKNOWN_NODE.value
            result.drops[DropReason.UNKNOWN_NODE.value] += 1
            return None
        return decoded

    def _stale(self, decoded: Decoded, tick: int, stopped: bool) -> bool:
        """An answer to a stale Sync (module docstring; ``stopped``: it came from a node the
        master had stopped or reset): counted and an event; True to drop it."""
        nid = decoded.node_id
        if nid is None or decoded.kind not in ANSWER_KINDS:
            return False
        if decoded.kind == "Heartbeat" and decoded.signals.get("NodeState") != NMT_OPERATIONAL:
            return False  # NMT news (stopped, pre-operational): the master's
        if stopped:
            why = "stopped"  # computed before the master stopped or reset it
        elif (
            self.answer_ticks and decoded.kind in self._tick_kinds and decoded.counter != tick & 0xF
        ):
            why = "tick"  # the answer to an older Sync than this tick's
        else:
            return False
        result = self.result
        result.stale_answers += 1
        result.sim_node_drops.setdefault(nid, Counter())[STALE_ANSWER] += 1
        self.event(
            tick * self.dt_h, STALE_ANSWER, nid, frame=decoded.kind, counter=decoded.counter,
            tick=tick, why=why,
        )  # fmt: skip
        return True

    def _foreign_sync(self, msg: can.Message, tick: int, t_s: float) -> None:
        """A frame on the Sync id the simulator did not send: counted and logged as an event
        (the only Sync sender knows every other one is not its own)."""
        self.result.foreign_syncs += 1
        detail: dict = {"tick_now": tick, "data": bytes(msg.data).hex()}
        try:
            sig = self.decoder.decode(msg).signals
            detail.update(tick=int(sig["Tick"]), period_ms=sig["PeriodMs"])
        except DecodeError as exc:
            detail["reason"] = exc.kind
        self.event(t_s / 3600.0, FOREIGN_SYNC, None, **detail)

    def command(self, decoded: Decoded | None) -> int | None:
        """Take the set-point of a decoded Cmd frame (clamped to the converter's rating);
        returns its node id (None: not a Cmd of a node of the scenario)."""
        if decoded is None or decoded.kind != "Cmd":
            return None
        i = self.pos.get(decoded.node_id)
        if i is None:
            return None
        if decoded.signals["PowerSetpoint"] is not None:
            self.power[i] = self.guard.setpoint(i, float(decoded.signals["PowerSetpoint"]))
        return decoded.node_id

    def hold_lost(self, alive: np.ndarray) -> None:
        """Once per tick: a lost node supplies no power (until it gives a new set-point); a
        converter whose Cmd frames stopped for the watchdog time ramps to zero."""
        self.power = self.guard.watchdog(np.where(alive, self.power, 0.0), alive)

    def _guard_event(self, kind: str, node: int | None = None, **detail) -> None:
        self.event(self._t_h, kind, node, **detail)

    def truth(self, tick: int, t_h: float, load: np.ndarray, alive: np.ndarray) -> None:
        """The ground truth of the tick on ``/sim/truth``; with a physical plant also what it
        does over its first sub-step from now (voltage, OCV, current, power delivered and the
        converters' tracking error, set-point - delivered)."""
        network = self.plant.network
        if network is not None:
            network.alive = alive
        if self.sensors is not None:
            self._soc_error(tick)
        if self.log is None:
            return
        physical = None
        if self.plant.physical or network is not None:
            power = np.where(alive, self.power, 0.0)
            out = self.plant.output(t_h, power)
            physical = {}
            if self.plant.physical:
                physical = {
                    "voltage": out.voltage, "ocv": out.ocv, "current": out.current,
                    "delivered": out.delivered, "tracking_error": power - out.delivered,
                }  # fmt: skip
            if network is not None:  # the DC network (bus_sim/plant/network/)
                physical.update(out.fields())  # type: ignore[attr-defined]
            if self.sensors is not None:  # the nodes' own estimates (their Soc frames)
                physical["soc_measured"] = self.soc_measured.copy()
        self.log.truth(tick, t_h, self.ids, self.soc, self.power, load, alive, physical)

    def advance(self, dt_h: float, alive: np.ndarray | None = None) -> None:
        """The plant over ``dt_h`` hours with the held set-points (of the ``alive`` nodes),
        in the model's own sub-steps (bus_sim/core/plantrun.py)."""
        power = self.power if alive is None else np.where(alive, self.power, 0.0)
        if self.plant.network is not None:
            self.plant.network.alive = self.alive(self.tick_now) if alive is None else alive
        self.soc = self.plant.advance(power, dt_h, self._t_h)

    def heartbeat_loss(self, lost: LostNode, silence_ticks: int) -> None:
        """Log a detected loss (the one writer of the ``heartbeat_loss`` event) and send the
        node NMT stop."""
        if self.log is not None:
            t_silent = 0 if lost.last_heard is None else lost.last_heard + 1
            self.log.event(
                lost.t_h,
                HEARTBEAT_LOSS,
                lost.node,
                last_heard_tick=lost.last_heard,
                silence_ticks=silence_ticks,
                t_silent_h=t_silent * self.dt_h,
            )
        self.nmt.stop(lost.node, lost.tick)

    def rejoined(self, node: int) -> None:
        """A lost node booted up again (the NMT master): a later loss is logged again."""
        self._loss_logged.discard(node)

    def event(self, t_h: float, kind: str, node: int | None = None, **detail) -> None:
        if self.log is not None:
            self.log.event(t_h, kind, node, **detail)

    def finish(self, ended: int | None = None) -> BusRunResult:
        """The run's counts (Meas lost, fault frames, wall time); node processes are sent the
        end of the run (``RunEnd`` with reason ``ended``, bus_sim/core/bootup.py, default
        completed; not logged); closes the fault layer."""
        self.nmt.end_run(self.tick_now, RUN_COMPLETED if ended is None else ended)
        result = self.result
        result.meas_lost = self.layer.meas_loss.lost
        result.fault_frames = self.layer.sim_faults.sent.copy()
        result.wall_s = time.perf_counter() - self._started
        if self.security is not None:
            result.drops.update(self.security.drops(None))
            result.security = self.security.summary()
        result.plant = self.guard.counts.copy()
        result.plant_ticks = self.guard.ticks.copy()
        if self.plant.network is not None:
            result.network = self.plant.network.summary()
        if self.soc_error is not None:
            result.soc_error = dict(self.soc_error)
            faults = self.sensors.faults if self.sensors is not None else None
            if faults:  # the sensor fault rows and how much they changed
                kinds = sorted({s.kind for s in faults.specs})
                result.soc_error["sensor_faults"] = {"kinds": kinds, "bess_ticks": faults.acted}
        self.bus.shutdown()
        return result
