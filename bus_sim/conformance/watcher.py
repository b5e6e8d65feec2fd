"""The watcher of a ``bess-hil sim --dut`` run: :class:`Conformance`, the listener of a
:class:`bus_sim.conformance.bustap.TapBus` on the simulator's bus and the engine's ``watch``.
It keeps one :class:`bus_sim.conformance.monitor.DutWatch` per DUT (what is watched: see
:mod:`bus_sim.conformance.monitor`) and judges them when the run is over
(:mod:`bus_sim.conformance.checks`, :mod:`bus_sim.conformance.bounds`,
:mod:`bus_sim.conformance.verdict`).

The tap sees the wire: with a ``[security]`` profile, secured frames. :meth:`Conformance.secure`
gives the watcher the run's SecOC context and the DUTs' endpoints
(:mod:`bus_sim.conformance.secview`); :meth:`Conformance.attach` puts the DUT fault layer on
the engine's bus (:class:`bus_sim.conformance.dutfaults.DutFaultLayer`), which tells the
watcher, frame by frame, what the simulator made of each frame of a DUT (the plain frame its
endpoint verified, or why it refused it; the fault that damaged it).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import can

from bus_sim.conformance.bounds import node_bounds
from bus_sim.conformance.bustap import TapBus
from bus_sim.conformance.checks import judge
from bus_sim.conformance.dutfaults import DutFaultLayer
from bus_sim.conformance.monitor import DUT_KINDS, NMT_STATES, Arrival, DutWatch, NmtSent
from bus_sim.conformance.secview import SecureView
from bus_sim.conformance.series import NetworkSeries
from bus_sim.conformance.verdict import DutVerdict, write_log
from dbc.codec import Decoded, get_codec
from dbc.layout import RUN_END_ID
from dbc.nmt import NMT_ID

if TYPE_CHECKING:
    from bus_sim.core.engine import TickEngine
    from bus_sim.logs.runlog import RunLog


class Conformance:
    """The watcher of a ``bess-hil sim --dut`` run (see the module docstring).

    ``duts``: the node-IDs judged; ``tolerance``: on the Est and Cmd values against the
    reference's; ``bounds_only``: judge the DUTs on the paper's bounds instead of the reference
    (the network's figures per tick are then kept,
    :class:`bus_sim.conformance.series.NetworkSeries`). :meth:`finish` judges them.
    """

    def __init__(self, scenario, duts, *, tolerance: float, bounds_only: bool = False) -> None:
        self.scenario = scenario
        self.codec = get_codec()
        self.watches = {nid: DutWatch(scenario, nid) for nid in duts}
        self.tolerance = tolerance
        self.bounds_only = bounds_only
        self.series: NetworkSeries | None = NetworkSeries(scenario) if bounds_only else None
        self.verdicts: list[DutVerdict] = []
        self.tick: int | None = None  # the tick of the last Sync sent
        self.sync_id = self.codec.frame_id("Sync")
        self._pending: dict[int, tuple[can.Message, Arrival]] = {}  # id(msg) -> its arrival
        self.realtime = False
        self.lost: list = []  # the clock's LostNode records, at the end
        self.view = SecureView(None)
        self.layer: DutFaultLayer | None = None  # on the engine's bus (attach)
        #: id(wire) -> the DUT frame received, until the layer says what became of it
        self._incoming: dict[int, tuple[can.Message, DutWatch, str, int | None, float]] = {}

    @property
    def duts(self) -> list[int]:
        return list(self.watches)

    def secure(self, security, key_file: str | None = None) -> None:
        """The run's SecOC context (:class:`bus_sim.core.secured.SecurityContext`, None: off):
        the DUTs' endpoints are made from their own key shares (``key_file``'s or the seed's);
        before the tap carries a frame."""
        self.view = SecureView(security)
        endpoints = SecureView.dut_endpoints(self.scenario, self.watches, key_file)
        for nid, w in self.watches.items():
            w.endpoint = endpoints.get(nid)

    def tap(self, bus: can.BusABC) -> TapBus:
        """``bus`` with every frame shown to this watcher."""
        return TapBus(bus, self)

    def attach(self, engine: TickEngine, realtime: bool) -> None:
        """Be told what ``engine`` does with every frame it receives; the fault rows at the
        DUTs applied on its bus (outermost: :class:`DutFaultLayer`)."""
        engine.watch = self.accounted
        self.realtime = realtime
        self.layer = DutFaultLayer(
            engine.bus.layer, self.scenario, self.duts, self, engine.secured, engine.security
        )
        engine.bus.layer = self.layer

    def fault_counts(self) -> dict[int, dict[str, int]]:
        """DUT -> the frames the simulator's fault rows changed, lost or sent, by
        ``kind/Message`` (only DUTs a row hit)."""
        if self.layer is None:
            return {}
        return {n: dict(sorted(c.items())) for n, c in self.layer.applied.items() if c}

    # ------------------------------------------------------------------ the tap's listener
    def sent(self, msg: can.Message, wall_s: float) -> None:
        fid = msg.arbitration_id
        if msg.is_extended_id or fid == RUN_END_ID:
            return
        plain = self.view.sent_plain(msg)  # None: not the simulator's own (an attack frame)
        data = bytes(plain.data) if plain is not None else b""
        sync = plain is not None and fid == self.sync_id
        if sync and len(data) >= 4:
            self.tick = int.from_bytes(data[:4], "little")
            self._pending.clear()  # every frame received before was accounted
            self._incoming.clear()
        parsed = self.codec.parse_id(fid)
        if plain is None:
            pass
        elif fid == NMT_ID and len(data) == 2:
            for w in self.watches.values():
                if data[1] in (0, w.node):
                    w.nmt.append(NmtSent(self.tick, wall_s, data[0]))
        elif parsed is not None and parsed[0] == "Meas":
            meas_tick = 0 if self.tick is None else self.tick + 1  # Meas(k) precedes Sync(k)
            if parsed[1] in self.watches:
                self.watches[parsed[1]].meas_ticks.add(meas_tick)
            if self.series is not None:
                self.series.meas(meas_tick, plain)
        for w in self.watches.values():
            w.feed(msg, self.tick, sync)  # the wire frame, through the DUT's endpoint

    def received(self, msg: can.Message, wall_s: float) -> None:
        fid = msg.arbitration_id
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return
        parsed = self.codec.parse_id(fid)
        sender = parsed[1] if parsed is not None else None
        w = self.watches.get(sender) if sender is not None else None
        if w is not None and parsed is not None and parsed[0] in DUT_KINDS:
            if self.layer is not None:  # the run: the layer tells what became of it (took)
                self._incoming[id(msg)] = (msg, w, parsed[0], self.tick, wall_s)
            elif self.view.secured(fid):  # a secured frame before the run: not read
                w.arrive_unread(msg, parsed[0], self.tick, wall_s)
            else:
                w.arrive(msg, parsed[0], self.tick, wall_s)  # the start-up: not accounted
        for other in self.watches.values():
            if other.node != sender and fid != RUN_END_ID:
                other.feed(msg, self.tick, False)  # (a Sync received is not the simulator's)

    # ------------------------------------------------------------------ the DUT fault layer
    def took(
        self, wire: can.Message, plain: can.Message | None, reason: str | None, faulted: str | None
    ) -> None:
        """What the simulator made of the DUT's frame ``wire``: ``plain`` the frame its engine
        gets (None: its SecOC endpoint refused it, for ``reason``), ``faulted`` the simulator's
        fault that damaged it (None: as the DUT sent it)."""
        held = self._incoming.pop(id(wire), None)
        if held is None or held[0] is not wire:
            return
        _, w, kind, tick, wall_s = held
        if not self.view.secured(wire.arbitration_id):
            arrival = w.arrive(wire, kind, tick, wall_s)  # the plain layout: as it was sent
        elif plain is not None and faulted is None:
            arrival = w.arrive(wire, kind, tick, wall_s, plain)
        else:
            arrival = w.arrive_unread(wire, kind, tick, wall_s)
        arrival.faulted = faulted
        if plain is None:
            arrival.verdict = reason or "dropped"
        elif tick is not None and arrival.state != NMT_STATES[0]:  # boot-ups: never accounted
            self._pending[id(plain)] = (plain, arrival)

    # ------------------------------------------------------------------ the engine's watch
    def accounted(
        self, msg: can.Message, tick: int, decoded: Decoded | None, reason: str | None
    ) -> None:
        held = self._pending.pop(id(msg), None)
        if held is not None and held[0] is msg:
            arrival = held[1]
            arrival.verdict = "ok" if decoded is not None else (reason or "dropped")
            arrival.signals = dict(decoded.signals) if decoded is not None else None
        if self.series is not None and decoded is not None:
            self.series.accepted(tick, decoded)

    # ------------------------------------------------------------------ the end of the run
    def finish(self, log: RunLog | None, lost: list) -> list[DutVerdict]:
        """Judge every DUT (:mod:`bus_sim.conformance.checks`, with ``bounds_only`` the
        bounds of :mod:`bus_sim.conformance.bounds`), write the verdicts into ``log`` while it
        is open (:func:`bus_sim.conformance.verdict.write_log`); ``lost``: the clock's lost
        nodes (:class:`bus_sim.core.liveness.LostNode`)."""
        last = -1 if self.tick is None else self.tick
        trace = self.series.trace() if self.series is not None else None
        mode = "realtime" if self.realtime else "lockstep"
        self.verdicts = []
        for nid, w in self.watches.items():
            checks = judge(
                w,
                last_tick=last,
                lost=lost,
                realtime=self.realtime,
                tolerance=self.tolerance,
                bounds_only=self.bounds_only,
                secured=self.view.on,
            )
            if self.bounds_only:
                checks += node_bounds(trace, self.scenario, nid)
            self.verdicts.append(DutVerdict(nid, mode, self.tolerance, self.bounds_only, checks))
        if log is not None:
            write_log(log, self.verdicts, self.watches, self.scenario.timing.period_h, last)
        return self.verdicts
