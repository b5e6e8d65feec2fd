"""Every node on the simulated CAN bus, driven without threads: :func:`run_simbus`.

The run has a private lockstep :class:`bus_sim.simbus.Medium` (channel ``bess0``, the
scenario's ``timing.bitrate``). Each node has its own :class:`bus_sim.simbus.SimBus` (its
own controller: TEC, REC and bus-off are per node) whose acceptance filters are exactly what
the node listens to (Sync, its Meas, its neighbours' Est, NMT), so the wire hands it only
those. The bus's listener passes each frame through the node's
:class:`bus_sim.core.faultbus.NodeFaultLayer` (``rx``) to a :class:`bms_node.group.NodeGroup`;
a Sync is collected until it has been delivered to every node, then the group integrates all
the nodes that took it in one kernel call, and each node's answers go through its layer's
``tx`` onto its own bus, within the same slot (they compete in the arbitration that follows).

The simulator's bus joins the medium last, so its listener is the last receiver of every
frame (and, with ``receive_own_messages``, gets its own frames back when they leave the
wire): it releases the collected Syncs and records the frames in wire order for
:class:`bus_sim.core.wireclock.WireLockstepClock`. Its frames go out in send order
(``tx_fifo``: the Meas before the Sync, as on the other buses). The results equal those of
the threaded runner on python-can's virtual bus (tests/test_simbus_run.py) whenever the bus
is not overloaded.
"""

from __future__ import annotations

from collections.abc import Iterable
from contextlib import ExitStack
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import can

from bms_node.group import NodeGroup
from bus_sim.core.engine import TickEngine
from bus_sim.core.faultbus import NodeFaultLayer
from bus_sim.core.realtime import dbc_cycle_ms
from bus_sim.core.secured import SecurityContext
from bus_sim.core.wireclock import WireLockstepClock
from bus_sim.logs.runlog import RunLog
from bus_sim.runners.buses import progress_bar, run_info
from bus_sim.runners.node_state import log_node_state
from bus_sim.runners.result import RunResult
from bus_sim.runners.wire_faults import apply as apply_wire_faults
from bus_sim.simbus import ChannelStats, Medium, SimBus

if TYPE_CHECKING:
    from hil_scenarios.model import Scenario

#: The logged channel of the simulated bus (and the medium's name).
WIRE_CHANNEL = "bess0"
#: The plant channel (Meas, Cmd) of a scenario with ``[timing] plant_channel = true``.
PLANT_CHANNEL = "bess1"
#: Frames per ``bess_hil.CanFrameBatch`` message of a simulated-bus run log (about a tick of
#: 127 nodes): the MCAP library's per-message cost is paid once per batch, not per frame.
FRAMES_PER_MESSAGE = 512
#: Beyond this many nodes a simulated-bus run log has no ``/signals`` topics (one JSON message
#: per frame, half the cost of a 127-node run) unless asked for; every reader works from the
#: raw frames.
SIGNALS_MAX_NODES = 32


def cycle_s(scenario: Scenario) -> float:
    """A tick's wire budget, s: ``timing.cycle_ms`` or the DBC's Sync cycle time."""
    ms = scenario.timing.cycle_ms
    return (ms if ms is not None else dbc_cycle_ms()) / 1000.0


@dataclass
class WireReport:
    """One simulated channel of a run: the medium's statistics and the offered load per tick
    (wire time of the frames offered for the tick's slot / slot length; above 1.0 the tick's
    frames cannot fit, whereas the carried load per slot, ``stats.slots``, stops at 1.0)."""

    stats: ChannelStats
    cycle_s: float
    offered: list[float] = field(default_factory=list)
    overwritten: int = 0  # unsent node frames replaced by the node's next ones (congestion)
    overloaded_ticks: int = 0  # ticks whose slot ended with frames still pending

    @property
    def offered_mean(self) -> float:
        return sum(self.offered) / len(self.offered) if self.offered else 0.0

    @property
    def offered_worst(self) -> float:
        return max(self.offered, default=0.0)

    def to_dict(self) -> dict:
        return {
            **self.stats.to_dict(),
            "cycle_s": self.cycle_s,
            "offered_mean": self.offered_mean,
            "offered_worst": self.offered_worst,
            "overwritten": self.overwritten,
            "overloaded_ticks": self.overloaded_ticks,
        }


class WireNodes:
    """The nodes of ``group`` as listeners on ``medium`` (and Meas / Cmd on ``plant``, if
    given); see the module docstring."""

    def __init__(
        self,
        group: NodeGroup,
        layers: dict[int, NodeFaultLayer],
        medium: Medium,
        plant: Medium | None = None,
    ):
        self.group = group
        self.layers = layers
        self.media = [medium] if plant is None else [medium, plant]
        self.buses: dict[int, SimBus] = {}
        self.plant_buses: dict[int, SimBus] = {}
        #: wire time of the frames the nodes offered, per medium (reset by the clock)
        self.offered = [0.0 for _ in self.media]
        #: set by the clock when the last slot ended with frames pending: a node's new answers
        #: then replace its unsent older ones (one transmit buffer per message, as a CANopen
        #: PDO's), counted in :attr:`overwritten`
        self.congested = False
        self.overwritten = 0
        self.sim_buses: list[SimBus] = []  # the simulator's: its stale frames are replaced too
        self.plant_out: list[tuple[SimBus, can.Message]] = []  # Cmd frames for the plant wire
        self._syncs: dict[int, tuple[can.Message, set[int]]] = {}  # id(msg) -> (msg, nodes)
        self._after: dict[int, list[can.Message]] = {}  # frames behind a node's collected Sync
        codec = group.codec
        self._sync_id = codec.frame_id("Sync")
        self._cmd_ids = {codec.frame_id("Cmd", nid) for nid in group.nodes}
        for nid, node in group.nodes.items():
            meas = codec.frame_id("Meas", nid)
            ids = sorted(node.frame_ids - {meas}) if plant is not None else sorted(node.frame_ids)
            self.buses[nid] = SimBus(
                medium.channel,
                can_filters=_exact(ids),
                medium=medium,
                name=f"node{nid}",
                listener=self._listener(nid),
            )
            if plant is not None:
                self.plant_buses[nid] = SimBus(
                    plant.channel,
                    can_filters=_exact([meas]),
                    medium=plant,
                    name=f"node{nid}",
                    listener=self._listener(nid),
                )

    def _queued(self) -> int:
        return sum(m.pending for m in self.media)

    def _listener(self, nid: int):
        layer = self.layers[nid]
        after = self._after
        deliver_one = self.group.deliver_one
        sync_id = self._sync_id
        syncs = self._syncs

        passthrough = not layer  # no fault of this node: the layer would pass every frame

        def on_frame(msg: can.Message) -> None:
            for frame in (msg,) if passthrough else layer.rx(msg):
                queued = after.get(nid)
                if queued is not None:
                    queued.append(frame)  # behind this node's Sync, still collected
                elif frame.arbitration_id == sync_id:
                    entry = syncs.get(id(frame))
                    if entry is None:
                        syncs[id(frame)] = (frame, {nid})
                    else:
                        entry[1].add(nid)
                    after[nid] = []
                else:
                    answers = deliver_one(frame, nid)
                    if answers:
                        self._send(answers)

        return on_frame

    def release(self) -> None:
        """Every collected Sync has reached all its receivers: step the nodes, send answers."""
        if not self._syncs:
            return
        syncs, after = list(self._syncs.values()), list(self._after.items())
        self._syncs.clear()  # in place: the listeners hold these dicts
        self._after.clear()
        for msg, nodes in syncs:
            self._send(self.group.deliver(msg, to=nodes))
        for nid, frames in after:
            for frame in frames:
                self._send(self.group.deliver_one(frame, nid))

    def new_tick(self) -> None:
        """Before the simulator offers a tick's frames: under congestion its unsent frames
        of earlier ticks (Meas, Sync) are replaced by the new ones, as the nodes' are."""
        if self.congested and self.sim_buses:
            before = self._queued()
            for bus in self.sim_buses:
                bus.flush_tx_buffer()
            self.overwritten += before - self._queued()

    def _send(self, answers: dict[int, list[can.Message]]) -> None:
        plant, cmd_ids = bool(self.plant_buses), self._cmd_ids
        for nid, frames in answers.items():
            layer, bus = self.layers[nid], self.buses[nid]
            keep: list[can.Message] = []
            if self.congested and frames and self.group.nodes[nid].event:
                # event-triggered Est: one transmit buffer per message, so an unsent Est or
                # Heartbeat stays until the node has a newer one (its neighbours must get
                # every Est the node couples on, and the Heartbeat keeps it alive)
                new_ids = {f.arbitration_id for f in frames}
                keep = [m for m in self.media[0].pending_of(bus) if m.arbitration_id not in new_ids]
            if self.congested and frames:
                before = sum(m.queued for m in self.media)
                bus.flush_tx_buffer()
                for msg in keep:
                    bus.send(msg)
                if plant:
                    self.plant_buses[nid].flush_tx_buffer()
                self.overwritten += before - sum(m.queued for m in self.media)
            for frame in frames:
                for out in layer.tx(frame) if layer else (frame,):
                    if plant and out.arbitration_id in cmd_ids:
                        # offered when the clock has brought the plant wire up to this
                        # moment of the main wire (two wires, one causality)
                        self.plant_out.append((self.plant_buses[nid], out))
                        self.offered[1] += self.media[1].wire_time(out)
                    else:
                        bus.send(out)
                        self.offered[0] += self.media[0].last_offer_s

    def take_offered(self) -> list[float]:
        """Per medium, the wire time (s) offered since the last call: the simulator's frames,
        then the nodes' (the clock's offered load of a tick); resets both."""
        out = []
        for i, bus in enumerate(self.sim_buses):
            out.append(bus.offered_s + self.offered[i])
            bus.offered_s = 0.0
            self.offered[i] = 0.0
        return out

    def shutdown(self) -> None:
        for bus in [*self.buses.values(), *self.plant_buses.values()]:
            bus.shutdown()


def _exact(ids: Iterable[int]) -> list[can.typechecking.CanFilter]:
    return [{"can_id": fid, "can_mask": 0x7FF, "extended": False} for fid in ids]


class PlantSplit(can.BusABC):
    """The simulator's bus with a plant channel: Meas frames go to ``plant`` at once, every
    other frame is held until :meth:`release` (the clock sends the Sync once the tick's Meas
    frames are on the plant wire, as a simulator samples its plant before it syncs)."""

    def __init__(self, main: SimBus, plant: SimBus, plant_ids: set[int]) -> None:
        self.main, self.plant, self.plant_ids = main, plant, plant_ids
        self.sync_id = 0x080  # CANopen SYNC
        self.held: list[can.Message] = []
        self.channel_info = f"{main.channel} + plant {plant.channel}"
        super().__init__(channel=main.channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id in self.plant_ids:
            self.plant.send(msg)
        else:
            self.held.append(msg)

    def release(self) -> None:
        held, self.held = self.held, []
        for msg in held:
            self.main.send(msg)

    def _recv_internal(self, timeout: float | None):
        return None, False


def run_simbus(
    scenario: Scenario,
    log_path: str | None = None,
    *,
    estimator: str | None = None,
    progress=False,
    inject=None,
    node_layer=NodeFaultLayer,
    wire_faults=None,
    channel: str | None = None,
    signals: bool | None = None,
    key_file: str | None = None,
) -> RunResult:
    """Lockstep on the simulated CAN bus, every node in this process, no threads.

    ``wire_faults(medium, scenario, cycle_s)``: a hook that adds CAN-layer faults to the medium
    (default: the scenario's ``wire_error`` faults, :func:`bus_sim.runners.wire_faults.apply`).
    The log writes the frames in the compact ``bess_hil.CanFrameBatch`` form
    (:data:`FRAMES_PER_MESSAGE`) and the ``/signals`` topics when ``signals`` (default: up to
    :data:`SIGNALS_MAX_NODES` nodes).
    """
    if signals is None:
        signals = scenario.n <= SIGNALS_MAX_NODES
    kind = estimator or scenario.estimator.kind
    slot_s = cycle_s(scenario)
    name = WIRE_CHANNEL if channel is None else str(channel)
    with ExitStack() as stack:
        bitrate = scenario.timing.bitrate
        medium = Medium(name, bitrate=bitrate, clock="lockstep")
        plant = None
        if scenario.timing.plant_channel:
            plant_rate = scenario.timing.plant_bitrate or bitrate
            plant = Medium(PLANT_CHANNEL, bitrate=plant_rate, clock="lockstep")
        group = NodeGroup.from_scenario(scenario, kind)
        layers = {nid: node_layer(scenario, nid) for nid in scenario.node_ids}
        security = SecurityContext.for_run(scenario, key_file)
        if security is not None:
            layers = {nid: security.node_layer(lay, nid) for nid, lay in layers.items()}
        nodes = WireNodes(group, layers, medium, plant)
        stack.callback(nodes.shutdown)
        wire: list[can.Message] = []
        sims = [
            SimBus(m.channel, medium=m, receive_own_messages=True, tx_fifo=True, name="simulator")
            for m in nodes.media
        ]  # joined last: the last receiver of every frame
        for bus in sims:
            stack.callback(bus.shutdown)
        nodes.sim_buses = sims
        split = None
        engine_bus: can.BusABC = sims[0]
        if plant is not None:
            meas_ids = {group.codec.frame_id("Meas", nid) for nid in scenario.node_ids}
            split = engine_bus = PlantSplit(sims[0], sims[1], meas_ids)
            stack.callback(split.shutdown)  # the wrapper only: the sims close on their own
        log = None
        if log_path is not None:
            info = run_info(scenario, "simbus", name, "lockstep", kind)
            info["bitrate"] = bitrate
            info["cycle_ms"] = slot_s * 1e3
            if plant is not None:
                info["plant_channel"] = PLANT_CHANNEL
            if security is not None:
                info["security"] = security.record()
            log = RunLog(
                log_path, scenario, info, frames_per_message=FRAMES_PER_MESSAGE, signals=signals
            )
            stack.callback(log.close)
        engine = TickEngine(
            scenario,
            engine_bus,
            log=log,
            codec=group.decoder,  # the group's decoder: a frame the nodes took is not decoded again
            channel=name,
            inject=inject,
            security=security,
        )
        if log is not None and scenario.communication.event:
            log_node_state(engine, group, log)  # metrics from every node's estimate per tick
        sim_layer = engine.layer
        release = nodes.release

        def on_sim(msg: can.Message) -> None:
            release()  # the simulator is the last receiver: the frame reached every node
            if msg.is_rx and not msg.is_error_frame:
                wire.extend(sim_layer.rx(msg))
            elif not msg.is_error_frame:
                wire.append(msg)

        for bus in sims:
            bus.set_listener(on_sim)
        for m in nodes.media:
            (wire_faults or apply_wire_faults)(m, scenario, slot_s)
        reports = [WireReport(m.stats, slot_s) for m in nodes.media]
        clock = WireLockstepClock(
            nodes.media, wire, slot_s, progress=progress_bar(progress, scenario), nodes=nodes,
            reports=reports, split=split,
        )  # fmt: skip
        result = clock.run(engine)
        result.log_path = log_path
        result.timeouts = clock.late_cmds
        for nid, node in group.nodes.items():
            result.node_drops[nid] = node.drops.copy()
            if security is not None:
                result.node_drops[nid].update(security.drops(nid))
            result.node_lost[nid] = layers[nid].rx_lost
            result.node_faults[nid] = layers[nid].faults
        result.node_max_xi = group.run_max_xi()  # the nodes' own state, no frame
        run = RunResult(result=result, interface="simbus", channel=name)
        reports[0].overwritten = nodes.overwritten
        run.bus = reports
        return run
