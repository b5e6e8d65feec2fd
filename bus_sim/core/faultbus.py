"""Faults as a bus layer: a python-can bus wrapper between a node (or the simulator) and its bus.

:class:`FaultBus` wraps any python-can bus (virtual, remote, socketcan, ...) and hands every
frame that crosses it, in either direction, to a fault layer, the way an interaction-layer
disturbance sits between an ECU and the wire. The layer returns the frames that really cross:
none (lost), the frame, a changed frame, or more (held frames released, a command injected).
Because the faults live in the bus and not in the node or in one simulator loop, the same
scenario faults apply in-process in lockstep, in real time and in ``bess-hil node`` processes.

Node side (:class:`NodeFaultLayer`, one per node): the layer knows the tick from the Sync
frames it passes to the node, and a sent frame's tick from its alive counter.

=============== ================================================================================
node_loss       from the node's first Sync at or after the fault: nothing reaches the node and
                nothing it sends reaches the bus (a node that lost power).
frame_loss      frames the node listens to (its Meas, its neighbours' Est; never Sync) are lost
                at this receiver (:class:`bus_sim.faults.kinds.RxLoss`, seeded per receiver and id).
reboot          a CANopen NMT "reset node" command (id 0x000, data ``[0x81, node id]``) is
                handed to the node before its Meas (or Sync) of the fault's tick; the node obeys
                it (:meth:`bms_node.node.BmsNode.on_frame`) and answers as a fresh node.
delay           neighbours' Est frames are held and released after the Sync of the tick they
                are due in (:class:`bus_sim.faults.kinds.NodeFaults`).
stuck_estimate, frozen_counter, bad_crc, corrupt, wrong_dlc
                applied to the frames the node sends (:meth:`bus_sim.faults.kinds.NodeFaults.tx`).
=============== ================================================================================

Simulator side (:class:`SimFaultLayer`): ``frame_loss`` Meas frames not sent
(:class:`bus_sim.faults.kinds.MeasLoss`), ``babble`` and ``spoof`` frames sent at the start of each
tick (:class:`bus_sim.faults.kinds.SimFaults`; the simulator marks the start with
:meth:`FaultBus.start_tick`); the spoofer's Est frames are observed as they are received.

A wrapper without faults passes frames through unchanged, so a run without faults is the same
with or without it. The simulator's end of the run (``RunEnd``) is no frame of the scenario: a
node's layer always passes it (a node lost by a ``node_loss`` fault still ends with the run).
"""

from __future__ import annotations

import math
import time
from collections import Counter, deque

import can

from bus_sim.faults.kinds import MeasLoss, NodeFaults, RxLoss, SimFaults
from dbc.codec import get_codec
from dbc.errors import DecodeError
from dbc.layout import RUN_END_ID
from dbc.nmt import NmtCommand, nmt_frame


def nmt_reset(node_id: int) -> can.Message:
    """The CANopen NMT "reset node" command for ``node_id`` (0: every node)."""
    return nmt_frame(NmtCommand.RESET_NODE, node_id)


class FaultLayer:
    """No faults: every frame crosses unchanged. Subclasses change :meth:`rx` and :meth:`tx`."""

    def rx(self, msg: can.Message) -> list[can.Message]:
        """The frames to hand to the bus's user for ``msg`` received from the wire."""
        return [msg]

    def tx(self, msg: can.Message) -> list[can.Message]:
        """The frames to put on the wire for ``msg`` sent by the bus's user."""
        return [msg]

    def start_tick(self, tick: int) -> list[can.Message]:
        """Frames to send at the start of ``tick`` (the simulator side only)."""
        return []


class FaultBus(can.BusABC):
    """``bus`` seen through ``layer`` (see the module docstring).

    ``record``: keep every frame put on the wire in :attr:`transmitted` until
    :meth:`take_transmitted` (the simulator logs what it really sent). Closing the wrapper
    closes the wrapped bus unless ``owns_bus`` is false.
    """

    def __init__(
        self,
        bus: can.BusABC,
        layer: FaultLayer | None = None,
        record: bool = False,
        owns_bus: bool = True,
    ) -> None:
        self.bus = bus
        self.owns_bus = owns_bus
        self.layer = layer if layer is not None else FaultLayer()
        self.record = record
        self.transmitted: list[can.Message] = []
        self._ready: deque[can.Message] = deque()
        self.channel_info = f"faults over {getattr(bus, 'channel_info', bus)}"
        # python-can annotates channel as required, but BusABC.__init__ ignores it (its own
        # virtual bus passes None as well)
        super().__init__(channel=getattr(bus, "channel", None))  # type: ignore[arg-type]

    # ------------------------------------------------------------------ python-can hooks
    def recv(self, timeout: float | None = None) -> can.Message | None:
        """:meth:`can.BusABC.recv` (a frame, or None after ``timeout`` s; None: wait for one)
        without its per-frame filter and logging work when the wrapper has no filters of its
        own (the wrapped bus filters and logs): a node process receives every frame here."""
        if self._filters:
            return super().recv(timeout)
        ready = self._ready
        if ready:
            return ready.popleft()
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            msg, _ = self._recv_internal(timeout)
            if msg is not None:
                return msg
            if deadline is not None:
                timeout = deadline - time.monotonic()
                if timeout <= 0:
                    return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        ready = self._ready
        if ready:
            return ready.popleft(), True
        msg = self.bus.recv(timeout)
        while msg is not None:
            out = self.layer.rx(msg)
            if len(out) == 1:  # the usual case: one frame crosses
                return out[0], True
            ready.extend(out)
            if ready:
                return ready.popleft(), True
            msg = self.bus.recv(0.0)  # swallowed: what else is queued right now
        return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        for out in self.layer.tx(msg):
            self._put(out, timeout)

    def send_unfaulted(self, msg: can.Message) -> None:
        """Put ``msg`` on the wire past the fault layer (a test's injected frames)."""
        self._put(msg, None)

    def start_tick(self, tick: int) -> None:
        """The simulator starts ``tick``: the layer's frames of the tick start go out."""
        for out in self.layer.start_tick(tick):
            self._put(out, None)

    def _put(self, msg: can.Message, timeout: float | None) -> None:
        self.bus.send(msg, timeout)
        if self.record:
            self.transmitted.append(msg)

    def take_transmitted(self) -> list[can.Message]:
        out, self.transmitted = self.transmitted, []
        return out

    def shutdown(self) -> None:
        super().shutdown()
        if self.owns_bus:
            self.bus.shutdown()

    @property
    def state(self) -> can.BusState:
        return self.bus.state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self.bus.state = new_state

    def fileno(self) -> int:
        return self.bus.fileno()


class _NodeView:
    """What the node-side fault objects ask of a node: ``last_tick`` and ``reset()``.

    ``last_tick`` follows the node's own rule (the tick of the last Sync handled after a Meas
    frame; None after a reset); ``reset()`` queues the NMT reset command for the node.
    """

    def __init__(self, node_id: int) -> None:
        self.node_id = node_id
        self.last_tick: int | None = None
        self.measured = False
        self.commands: list[can.Message] = []

    def reset(self) -> None:
        self.commands.append(nmt_reset(self.node_id))
        self.last_tick = None
        self.measured = False


class _TxView:
    def __init__(self, tick: int | None) -> None:
        self.last_tick = tick


class NodeFaultLayer(FaultLayer):
    """The scenario's faults at node ``node_id``'s bus (see the module docstring).

    Counters: :attr:`rx_lost` (frames lost on receive), :attr:`blocked` (frames not passed
    after a node_loss, by direction), :attr:`faults` (the :class:`bus_sim.faults.kinds.NodeFaults`:
    ``applied``, ``held``, ``rebooted``).
    """

    def __init__(self, scenario, node_id: int) -> None:
        codec = self.codec = get_codec()
        self.node_id = node_id
        self.faults = NodeFaults(scenario, node_id)
        self.rx_loss = RxLoss(scenario, node_id)
        self.dead_from = scenario.loss_ticks[node_id]  # math.inf: never lost
        self.dead = False
        self.sync_id = codec.frame_id("Sync")
        self._sync_checker = codec.checker(period_ms=round(scenario.timing.period_s * 1000))
        self.meas_id = codec.frame_id("Meas", node_id)
        self.listens = {self.sync_id, self.meas_id} | {
            codec.frame_id("Est", j) for j in scenario.neighbours(node_id)
        }
        self._own = {codec.frame_id(k, node_id): k for k in ("Est", "Cmd", "Diag", "Heartbeat")}
        self.view = _NodeView(node_id)
        self.tick: int | None = None  # tick of the last Sync passed (never reset)
        self._tx_tick: int | None = None  # tick of the node's last Est/Cmd sent
        self.rx_lost = 0
        self.blocked: Counter[str] = Counter()
        self._active = bool(self.faults or self.rx_loss or not math.isinf(self.dead_from))

    def __bool__(self) -> bool:
        return self._active

    @property
    def rebooted(self) -> int | None:
        return self.faults.rebooted

    def _sync_tick(self, msg: can.Message) -> int | None:
        """The tick of a good Sync frame, judged as the node's checker judges it (E2E and the
        sequence rule: a babbled or spoofed Sync does not move the layer's clock)."""
        try:
            return int(self._sync_checker.check(msg).signals["Tick"])
        except (DecodeError, TypeError, ValueError, KeyError):
            return None  # a bad Sync: the node's checker drops it too

    def rx(self, msg: can.Message) -> list[can.Message]:
        fid = msg.arbitration_id
        if fid == RUN_END_ID:
            return [msg]  # the end of the run is no frame of the scenario: never lost
        if self.dead:
            self.blocked["rx"] += 1
            return []
        sync_tick = None
        if fid == self.sync_id:
            sync_tick = self._sync_tick(msg)
            if sync_tick is not None:
                if sync_tick >= self.dead_from:
                    self.dead = True
                    self.blocked["rx"] += 1
                    return []
                self.tick = sync_tick
        if not self._active or fid not in self.listens:
            return [msg]
        view = self.view
        if not self.rx_loss(msg, view):
            self.rx_lost += 1
            return []
        out: list[can.Message] = []
        for frame in self.faults.rx(msg, view):
            if view.commands:
                out += view.commands
                view.commands = []
            out.append(frame)
            if frame is msg and sync_tick is not None and view.measured:
                view.last_tick = sync_tick  # the node handles its Sync before what follows
        if view.commands:
            out += view.commands
            view.commands = []
        if fid == self.meas_id:
            view.measured = True  # handed to the node after any reset
        return out

    def tx(self, msg: can.Message) -> list[can.Message]:
        if self.dead:
            self.blocked["tx"] += 1
            return []
        if not self.faults:
            return [msg]
        kind = self._own.get(msg.arbitration_id)
        if kind in ("Est", "Cmd") and len(msg.data) > 1 and self.tick is not None:
            c = msg.data[1] & 0xF
            # the tick with this alive counter nearest to the last Sync's
            self._tx_tick = self.tick + ((c - self.tick + 8) % 16) - 8
        tick = self._tx_tick if kind is not None else self.tick
        return self.faults.tx([msg], _TxView(tick))


class SimFaultLayer(FaultLayer):
    """The scenario's simulator-side faults at the simulator's bus (see the module docstring)."""

    def __init__(self, scenario) -> None:
        codec = get_codec()
        self.meas_loss = MeasLoss(scenario)
        self.sim_faults = SimFaults(scenario)
        self._meas = {codec.frame_id("Meas", nid): nid for nid in scenario.node_ids}
        self._tick = 0
        self._observe = bool(self.sim_faults)
        self._loss = bool(self.meas_loss.specs)

    def start_tick(self, tick: int) -> list[can.Message]:
        self._tick = tick
        return self.sim_faults.frames(tick) if self.sim_faults else []

    def tx(self, msg: can.Message) -> list[can.Message]:
        if self._loss:
            nid = self._meas.get(msg.arbitration_id)
            if nid is not None and self.meas_loss.drop(self._tick, nid):
                return []
        return [msg]

    def rx(self, msg: can.Message) -> list[can.Message]:
        if self._observe:
            self.sim_faults.observe([msg])
        return [msg]
