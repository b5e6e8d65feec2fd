"""The lockstep clock on the simulated CAN bus: a tick is one slot of the wire, no wall waits.

Per tick k (t_k = k * period, hours), driving a :class:`bus_sim.core.engine.TickEngine` whose
bus is a :class:`bus_sim.simbus.SimBus` on a lockstep :class:`bus_sim.simbus.Medium`:

1. the tick's frames are offered (as :class:`bus_sim.core.lockstep.LockstepClock` does);
2. ``medium.run_until((k + 1) * cycle_s)``: the slot ``[k * cycle_s, (k + 1) * cycle_s)`` of
   bus time. The frames go out in arbitration order while they fit; the nodes are listeners
   (:class:`bus_sim.runners.wire.WireNodes`) whose answers to the Sync join the same slot. A
   frame that does not fit goes out in a later slot and arrives late; a node whose ``Cmd(k)``
   did not arrive in the slot is counted in ``late_cmds`` and its converter holds its last
   set-point (no wall-time wait, ever);
3. the slot's frames are accounted and logged in the order the wire delivered them (no
   re-sorting) at log time ``t_k + (bus time - k * cycle_s)``; the slot's load and counts are
   logged on ``/sim/bus``; set-points applied, plant advanced.

Everything is a function of the scenario: two runs give byte-identical logs.
"""

from __future__ import annotations

from bus_sim.core.engine import TickEngine
from bus_sim.core.result import BusRunResult
from bus_sim.progress import Progress


class WireLockstepClock:
    """Drives a :class:`TickEngine` slot by slot on ``media`` (see the module docstring).

    ``media``: the run's lockstep media (the first carries the Sync), all driven to the same
    slot end; ``wire``: the list the simulator bus's listener appends delivered frames to, in
    wire order (taken and cleared every slot); ``cycle_s``: the slot length, bus seconds.
    """

    def __init__(
        self,
        media,
        wire: list,
        cycle_s: float,
        *,
        progress: Progress | None = None,
        nodes=None,
        offered: list[float] | None = None,
    ) -> None:
        self.media = list(media)
        self.nodes = nodes  # has offered_s: wire time the nodes offered since the last reset
        self.offered = offered if offered is not None else []
        self.wire = wire
        self.cycle_s = cycle_s
        self.progress = progress
        self.lost_nodes: list = []
        self.late_cmds = 0

    def run(self, engine: TickEngine) -> BusRunResult:
        sc = engine.scenario
        result = engine.result
        cycle_s = self.cycle_s
        wire = self.wire
        cmd_ids = engine.cmd_ids
        wire_time = self.media[0].wire_time
        engine.start()
        try:
            for k in range(sc.timing.n_ticks + 1):
                t_h = k * engine.dt_h
                alive = engine.begin(k, t_h)
                load = engine.loads(t_h)
                own = engine.send_tick(k, load, alive)
                slot_start = k * cycle_s
                slots = [m.run_until(slot_start + cycle_s) for m in self.media]
                offered_s = sum(map(wire_time, own))
                if self.nodes is not None:
                    offered_s += self.nodes.offered_s
                    self.nodes.offered_s = 0.0
                self.offered.append(offered_s / cycle_s)
                if self.nodes is not None:
                    self.nodes.congested = any(slot.backlog for slot in slots)
                frames = sorted(wire, key=_wire_order) if len(self.media) > 1 else list(wire)
                wire.clear()
                pending = {nid for nid in engine.ids if alive[engine.pos[nid]]}
                counter = k & 0xF
                t_s = t_h * 3600.0 - slot_start
                for msg in frames:
                    decoded = engine.account(msg, k, t_s + msg.timestamp, msg.is_rx)
                    nid = engine.command(decoded)
                    if (
                        nid is not None
                        and decoded.counter == counter
                        and msg.arbitration_id in cmd_ids
                    ):
                        pending.discard(nid)
                self.late_cmds += len(pending)
                engine.hold_lost(alive)
                engine.truth(k, t_h, load, alive)
                if engine.log is not None:
                    for medium, slot in zip(self.media, slots):
                        record = _slot_record(medium, slot)
                        record["offered"] = self.offered[-1]
                        engine.log.bus(k, t_h, record)
                engine.advance(engine.dt_h)
                result.ticks = k + 1
                if self.progress is not None:
                    self.progress.update(t_h, result.frames)
        except KeyboardInterrupt:
            result.interrupted = True
        finally:
            engine.finish()
        if self.progress is not None:
            self.progress.close(max(result.ticks - 1, 0) * engine.dt_h, result.frames)
        return result


def _wire_order(msg) -> float:
    return msg.timestamp  # two channels: merged by the time each frame left its wire (stable)


def _slot_record(medium, slot) -> dict:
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
