"""The simulated CAN bus on the wall clock, every node a thread: :func:`run_simbus_realtime`.

The run is :func:`bus_sim.runners.inprocess.run_inprocess` in real time with every bus (the
simulator's and one per node, each its own controller) a :class:`bus_sim.simbus.SimBus` on one
private ``clock="wall"`` :class:`bus_sim.simbus.Medium` (channel ``bess0``, the scenario's
``timing.bitrate``): its thread delivers a frame when its last bit has left the wire on the
wall clock, frames waiting together are arbitrated, and error frames, retransmission, TEC/REC
and bus-off are the lockstep medium's. At the real-time clock's first firing the medium gets
the run's ticks (:meth:`bus_sim.simbus.Medium.set_schedule`: a frame is late when it leaves
more than a tick after it was offered) and the scenario's ``wire_error`` faults in
those ticks (:func:`bus_sim.runners.wire_faults.apply`). Every second of wall time the wire's
load, frames, late frames and waiting frames go to the log (``/sim/bus/wall``,
:meth:`bus_sim.logs.runlog.RunLog.bus_window`) and end up in the run's
:class:`WallWireReport` (the summary's lines, with the medium thread's CPU per frame).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from bus_sim.core.faultbus import NodeFaultLayer
from bus_sim.core.realtime import RealtimeClock, RealtimeOptions
from bus_sim.core.wireclock import slot_record
from bus_sim.runners.inprocess import run_inprocess
from bus_sim.runners.result import RunResult
from bus_sim.runners.simbus_lockstep import WIRE_CHANNEL
from bus_sim.runners.wire_faults import apply as apply_wire_faults
from bus_sim.simbus import ChannelStats, Medium, SimBus
from bus_sim.simbus.wallclock import WallDriver

if TYPE_CHECKING:
    from bus_sim.core.engine import TickEngine
    from hil_scenarios.model import Scenario


@dataclass
class WallWireReport:
    """The simulated channel of a real-time run: the medium's statistics (``stats.slots``:
    one :class:`bus_sim.simbus.SlotStats` per second of wall time), the tick (wall s) and
    the medium thread's figures (``driver``; None if no frame was ever sent)."""

    stats: ChannelStats
    tick_s: float
    driver: WallDriver | None

    @property
    def load_last(self) -> float:
        """Load of the last whole second (0 without one)."""
        return self.stats.slots[-1].load if self.stats.slots else 0.0

    @property
    def overloaded_seconds(self) -> int:
        """Seconds that ended with frames waiting longer than a tick."""
        return self.stats.overloaded_slots

    @property
    def cpu_per_frame_s(self) -> float:
        """CPU time of the medium thread per frame delivered, s."""
        if self.driver is None or not self.stats.frames:
            return 0.0
        return self.driver.cpu_s / self.stats.frames

    def to_dict(self) -> dict:
        d = self.driver
        return {
            **self.stats.to_dict(),
            "clock": "wall",
            "tick_s": self.tick_s,
            "window_s": d.window_s if d is not None else None,
            "load_per_window": [s.load for s in self.stats.slots],
            "medium_cpu_s": d.cpu_s if d is not None else 0.0,
            "medium_cpu_per_frame_s": self.cpu_per_frame_s,
            "delivery_lag_mean_s": d.lag_mean_s if d is not None else 0.0,
            "delivery_lag_max_s": d.lag_max_s if d is not None else 0.0,
        }


class WallWire:
    """The medium of a real-time run and what happens to it at the clock's firings
    (:func:`bus_sim.runners.inprocess.run_inprocess`'s ``wire``)."""

    def __init__(self, scenario: Scenario, options: RealtimeOptions, channel: str) -> None:
        self.scenario = scenario
        self.tick_s = options.tick_wall_s(scenario)
        self.time_scale = options.time_scale
        self.medium = Medium(channel, bitrate=scenario.timing.bitrate, clock="wall")
        self.origin_s: float | None = None
        self.faults: list = []
        self._logged = 0  # windows written to the log
        self.info: dict[str, Any] = {"bitrate": self.medium.bitrate, "clock": "wall"}

    def bus(self, who: int | None) -> SimBus:
        """The bus of the simulator (``who`` None) or of node ``who``."""
        name = "simulator" if who is None else f"node{who}"
        return SimBus(self.medium.channel, medium=self.medium, name=name)

    def on_tick(self, k: int, engine: TickEngine, clock: RealtimeClock) -> None:
        """At firing ``k``: the first puts the ticks and the wire faults on the medium, every
        one logs the wall-time windows that ended since the last."""
        if self.origin_s is None and clock.t0_wall is not None:
            self.origin_s = clock.t0_wall
            self.medium.set_schedule(self.origin_s, self.tick_s)
            self.faults = apply_wire_faults(self.medium, self.scenario, self.tick_s, self.origin_s)
        log = engine.log
        if log is None or self.origin_s is None:
            return
        stats = self.medium.stats
        slots = stats.slots[self._logged :]
        for i, slot in enumerate(slots, start=self._logged):
            wall_s = slot.end_s - self.origin_s
            log.bus_window(
                k * engine.dt_h,
                {
                    "window": i,
                    "t_h": wall_s * self.time_scale / 3600.0,
                    "wall_s": wall_s,
                    **slot_record(self.medium, slot),
                },
            )
        self._logged += len(slots)

    def report(self) -> WallWireReport:
        return WallWireReport(self.medium.stats, self.tick_s, self.medium.driver)


def run_simbus_realtime(
    scenario: Scenario,
    log_path: str | None,
    options: RealtimeOptions,
    *,
    channel: str | None = None,
    estimator: str | None = None,
    progress=False,
    key_file: str | None = None,
    node_layer=NodeFaultLayer,
    settle_s: float = 0.2,
) -> RunResult:
    """Real time on the simulated CAN bus, every node a thread (see the module docstring)."""
    name = WIRE_CHANNEL if channel is None else str(channel)
    wire = WallWire(scenario, options, name)
    run = run_inprocess(
        scenario,
        log_path,
        realtime=options,
        interface="simbus",
        channel=name,
        estimator=estimator,
        progress=progress,
        settle_s=settle_s,
        node_layer=node_layer,
        bus_factory=wire.bus,
        key_file=key_file,
        wire=wire,
    )
    run.bus = [wire.report()]
    return run
