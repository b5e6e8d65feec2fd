"""The lockstep clock on the simulated CAN bus: a tick is one slot of the wire, no wall waits.

Per tick k (t_k = k * period, hours), driving a :class:`bus_sim.core.engine.TickEngine` whose
bus is a :class:`bus_sim.simbus.SimBus` on a lockstep :class:`bus_sim.simbus.Medium`:

1. the tick's frames are offered (as :class:`bus_sim.core.lockstep.LockstepClock` does);
2. ``medium.run_until((k + 1) * cycle_s)``: the slot ``[k * cycle_s, (k + 1) * cycle_s)`` of
   bus time. The frames go out in arbitration order while they fit; the nodes are listeners
   (:class:`bus_sim.runners.simbus_lockstep.WireNodes`) whose answers to the Sync join the same slot. A
   frame that does not fit goes out in a later slot and arrives late; a node whose ``Cmd(k)``
   did not arrive in the slot is counted in ``late_cmds`` and its converter holds its last
   set-point (no wall-time wait, ever);
3. the slot's frames are accounted and logged in the order the wire delivered them (no
   re-sorting) at log time ``t_k + (bus time - k * cycle_s)``; the slot's load and counts are
   logged on ``/sim/bus``; set-points applied, plant advanced.

Everything is a function of the scenario: two runs give byte-identical logs.
"""

from __future__ import annotations

from collections.abc import Iterator

from bus_sim.core.drive import drive, end_tick
from bus_sim.core.engine import TickEngine
from bus_sim.core.result import BusRunResult
from bus_sim.progress import Progress
from bus_sim.simbus import SlotStats


class WireLockstepClock:
    """Drives a :class:`TickEngine` slot by slot on ``media`` (see the module docstring).

    ``media``: the run's lockstep media (the first carries the Sync; a second one the plant
    I/O, Meas and Cmd); ``wire``: the list the simulator buses' listeners append delivered
    frames to, in wire order (taken and cleared every slot); ``cycle_s``: the slot length,
    bus seconds; ``nodes``: the :class:`bus_sim.runners.simbus_lockstep.WireNodes` (the offered wire
    time of the tick, ``take_offered()``; the congestion flag); ``reports``: a
    :class:`bus_sim.runners.simbus_lockstep.WireReport` per medium (offered load per tick appended; needs
    ``nodes``); ``split``: with a plant channel, the
    simulator's :class:`bus_sim.runners.simbus_lockstep.PlantSplit`.

    With a plant channel a tick's slot has two phases: the plant wire carries the Meas
    frames first (for their wire time, at most the slot), while the main wire carries what
    is left of earlier slots; then the Sync and every other simulator frame is offered on the
    main wire, and both run to the slot's end (the nodes' Est on the main, Cmd on the plant
    wire). The frames of both are logged merged by the time they left their wire.
    """

    def __init__(
        self,
        media,
        wire: list,
        cycle_s: float,
        *,
        progress: Progress | None = None,
        nodes=None,
        reports=None,
        split=None,
    ) -> None:
        self.media = list(media)
        self.wire = wire
        self.cycle_s = cycle_s
        self.progress = progress
        self.nodes = nodes
        self.reports = reports
        self.split = split
        self.lost_nodes: list = []
        self.late_cmds = 0

    def _slots(self, own, slot_start: float) -> list:
        end = slot_start + self.cycle_s
        if self.split is None:
            return [m.run_until(end) for m in self.media]
        main, plant = self.media
        ids = self.split.plant_ids
        meas_s = sum(plant.wire_time(m) for m in own if m.arbitration_id in ids)
        t_meas = slot_start + min(self.cycle_s, meas_s)
        a_plant = plant.run_until(t_meas)
        a_main = main.run_until(t_meas)
        self.split.release()
        b_main = main.run_until(end)
        # the nodes answered the Sync when it left the main wire: their Cmd frames start on
        # the plant wire no earlier than that
        sync_id = self.split.sync_id
        t_sync = min(
            (m.timestamp for m in self.wire if m.arbitration_id == sync_id and not m.is_rx),
            default=t_meas,
        )
        b_plant = plant.run_until(min(max(t_sync, t_meas), end))
        for bus, msg in self.nodes.plant_out:
            bus.send(msg)
        self.nodes.plant_out.clear()
        c_plant = plant.run_until(end)
        return [_merge(a_main, b_main), _merge(_merge(a_plant, b_plant), c_plant)]

    def run(self, engine: TickEngine) -> BusRunResult:
        return drive(engine, self.progress, self._ticks(engine))

    def _ticks(self, engine: TickEngine) -> Iterator[float]:
        sc = engine.scenario
        cycle_s = self.cycle_s
        wire = self.wire
        cmd_ids = engine.cmd_ids
        two = len(self.media) > 1
        nodes = self.nodes
        reports = self.reports
        for k in range(sc.timing.n_ticks + 1):
            t_h = k * engine.dt_h
            alive = engine.begin(k, t_h)
            load = engine.loads(t_h)
            if nodes is not None:
                nodes.new_tick()
            own = engine.send_tick(k, load, alive)
            slot_start = k * cycle_s
            slots = self._slots(own, slot_start)
            if reports is not None:
                offered = nodes.take_offered()
                for i, report in enumerate(reports):
                    report.offered.append(offered[i] / cycle_s)
                    if slots[i].backlog:
                        report.overloaded_ticks += 1
            if nodes is not None:
                nodes.congested = any(slot.backlog for slot in slots)
            frames = sorted(wire, key=_wire_order) if two else list(wire)
            wire.clear()
            pending = engine.live(alive)
            counter = k & 0xF
            t_s = t_h * 3600.0 - slot_start
            for msg in frames:
                channel = msg.channel if two else None
                decoded = engine.account(msg, k, t_s + msg.timestamp, msg.is_rx, channel)
                nid = engine.command(decoded)
                if (
                    nid is not None
                    and decoded is not None  # (a commanding frame is a decoded one)
                    and decoded.counter == counter
                    and msg.arbitration_id in cmd_ids
                ):
                    pending.discard(nid)
            self.late_cmds += len(pending)
            engine.hold_lost(alive)
            end_tick(engine, k, t_h, load, alive)  # the truth, then the slot records
            if engine.log is not None:
                for i, (medium, slot) in enumerate(zip(self.media, slots)):
                    record = slot_record(medium, slot)
                    if reports is not None:
                        record["offered"] = reports[i].offered[-1]
                    engine.log.bus(k, t_h, record)
            yield t_h


def _merge(a: SlotStats, b: SlotStats) -> SlotStats:
    """The two phases of a tick's slot as one."""
    return SlotStats(
        a.start_s, b.end_s, a.busy_s + b.busy_s, a.frames + b.frames, a.late + b.late, b.backlog
    )


def _wire_order(msg) -> float:
    return msg.timestamp  # two channels: merged by the time each frame left its wire (stable)


def slot_record(medium, slot) -> dict:
    """One slot (lockstep) or wall-time window of ``medium`` as its log record's fields."""
    stats = medium.stats
    return {
        "channel": str(medium.channel),
        "load": slot.load,
        "frames": slot.frames,
        "late": slot.late,
        "backlog": slot.backlog,
        "error_frames": stats.error_frames,
        "retransmissions": stats.retransmissions,
        "collisions": stats.collisions,
    }
