"""The in-memory form of a scenario, as the loader returns it after validation.

Units: time in hours (the paper's T = 1 hourly scale) unless a name says ``_s`` (seconds);
SoC as a fraction in [0, 1]; power and load as *proportional* power P_i = K_i^E * P~_i, in
SoC per hour ("1/h"). A scenario written in kWh and kW is converted on load
(K_i^E = 1 / capacity_kwh), so everything downstream sees proportional units only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from bms_node.trigger import PERIODIC, Communication
from hil_scenarios.network import NetworkSpec
from hil_scenarios.plant import IDEAL, PlantSpec
from hil_scenarios.security import SecuritySpec
from hil_scenarios.sensors import SensorSpec

EstimatorKind = Literal["ppc", "linear", "prescribed_time"]
LoadKind = Literal["constant", "sine", "steps", "piecewise_linear", "csv"]

#: Smallest rho_inf a scenario may use. The DBC resolves estimate and power signals to 1e-5,
#: 100 times finer than this (docs/DESIGN.md section 6).
MIN_RHO_INF = 1e-3


@dataclass(frozen=True)
class LoadProfile:
    """A node's proportional load D_i(t) in 1/h (already scaled by K_i^E when given in kW).

    kind       parameters used
    constant   value
    sine       offset + amplitude * sin(omega * t + phase), omega in rad/h, phase in rad
    steps      times (h, increasing) and values: value[k] from times[k] on; values[0] before
    piecewise_linear  points: ((t_h, value), ...) linearly interpolated, held beyond the ends
    csv        points read from a CSV file of (time_h, value) rows (as piecewise_linear)
    """

    kind: LoadKind
    value: float = 0.0
    offset: float = 0.0
    amplitude: float = 0.0
    omega: float = 1.0
    phase: float = 0.0
    times: tuple[float, ...] = ()
    values: tuple[float, ...] = ()
    points: tuple[tuple[float, float], ...] = ()
    source: str = ""  # the CSV file, for messages

    @property
    def continuous(self) -> bool:
        """False for step profiles, which break the paper's Assumption 1 (bounded dD/dt)."""
        return self.kind != "steps"


@dataclass(frozen=True)
class NodeSpec:
    """One BESS and its management node."""

    id: int  # CANopen node-ID, 1..127
    soc0: float  # initial SoC E_i(0)
    k_e: float  # K_i^E = 1/(Q_i V_i) in 1/kWh; 1.0 when the scenario is written in proportional units
    rating: float  # max |P_i| in 1/h (proportional)
    load: LoadProfile


@dataclass(frozen=True)
class GainSet:
    """Gains of one estimator channel (power or SoC), paper notation, time in hours."""

    k: float  # coupling gain
    k_r: float  # robustness (leak) gain, 1/h; the paper needs k_r > lambda
    rho0: float  # funnel width at t = 0; must exceed the initial disagreement
    rho_inf: float  # steady-state funnel width (>= MIN_RHO_INF)
    lam: float  # funnel decay rate lambda, 1/h


@dataclass(frozen=True)
class PrescribedTimeGains:
    """Gains of the prescribed-time comparator (reconstructed form, see bms_node.estimators)."""

    alpha: float = 1.0
    beta: float = 0.05
    t_p: float = 1.0  # prescribed time T_p, h
    h: float = 1.0  # exponent of mu(t) = (T_p / (T_p - t))^h
    mu_max: float = 50.0
    #: Integration sub-steps per tick for this estimator; 0 = the scenario's timing.substeps.
    #: Its sign term chatters with period two sub-steps, so an even sub-step count aliases the
    #: chattering away at the tick samples; 1 is the plain discrete-time implementation.
    substeps: int = 0


@dataclass(frozen=True)
class EstimatorSpec:
    """Which estimator the nodes run, with the gains of its two channels."""

    kind: EstimatorKind
    power: GainSet
    soc: GainSet
    linear_k: float = 1.0  # coupling gain of the linear comparator
    prescribed_time: PrescribedTimeGains = field(default_factory=PrescribedTimeGains)
    compare: tuple[EstimatorKind, ...] = ()  # extra estimators run beside it (Case 2)
    #: Response to a funnel escape (|xi| >= 1, always counted and reported): "reopen" widens
    #: the escaped edge's funnel so that |xi| = 0.9 and lets the widening decay at lambda;
    #: "saturate" only saturates xi at 0.999 (bounded coupling). Fixed-step and bus runs.
    on_escape: Literal["reopen", "saturate"] = "reopen"


@dataclass(frozen=True)
class Timing:
    duration_h: float
    period_s: float  # communication period (one tick), simulated seconds
    substeps: int  # estimator integration sub-steps per tick (zero-order hold of neighbours)
    bitrate: int  # CAN bitrate, bit/s, for bus-load figures
    silence_ticks: int  # a neighbour silent this many ticks is dropped from the neighbour set
    # a tick's wire budget on the simulated bus, ms (None: the DBC's Sync cycle time, 100 ms)
    cycle_ms: float | None = None
    # simulated bus: Meas and Cmd on a channel of their own (bess1), the rest on bess0
    plant_channel: bool = False
    # bitrate of the plant channel, bit/s (None: ``bitrate``)
    plant_bitrate: int | None = None
    # converter watchdog, simulated s: Cmd frames silent this long ramp the set-point to zero
    # (None: silence_ticks periods; bus_sim/core/plantguard.py)
    watchdog_s: float | None = None

    @property
    def period_h(self) -> float:
        return self.period_s / 3600.0

    @property
    def cmd_watchdog_s(self) -> float:
        """The converter watchdog in simulated seconds (default: silence_ticks periods)."""
        return self.silence_ticks * self.period_s if self.watchdog_s is None else self.watchdog_s

    @property
    def n_ticks(self) -> int:
        return int(round(self.duration_h / self.period_h))

    def tick_at(self, t_h: float) -> int:
        """The first tick at or after ``t_h`` hours (tick k is at k * period_h; a time within
        1e-9 of a period below a tick counts as that tick, so 0.1 h at 10 s is tick 36). The
        one hours-to-ticks rounding of a run: fault windows, node losses, scripted losses."""
        return math.ceil(t_h / self.period_h - 1e-9)


@dataclass(frozen=True)
class Fault:
    """One row of the faults table as written (kind, window, node; ``params`` the row's other
    keys, unparsed). What a run applies is its :class:`FaultSpec` in
    :attr:`Scenario.fault_specs`; the kinds and their parameters are in hil_scenarios/faults.py.
    """

    kind: str
    t_start_h: float
    t_end_h: float | None = None  # None: until the end of the run
    node: int | None = None
    params: dict[str, object] = field(default_factory=dict)


@dataclass(frozen=True)
class FaultSpec:
    """One row of the faults table parsed, once, by the loader (hil_scenarios/faults.py): its
    kind's parameters typed and range-checked in :attr:`params` (a dataclass of the kind's
    table entry, e.g. ``FrameLoss(rate, seed)``), its window in hours and in ticks
    [k0, k1) from :meth:`Timing.tick_at`. Every consumer (the fault layers, the attacks, the
    engine's events, the losses of the verdict) takes these; none parses a row again."""

    index: int  # position in the scenario's faults table: faults[index]
    kind: str
    node: int | None
    t_start_h: float
    t_end_h: float | None  # None: until the end of the run
    k0: int  # first tick of the window: timing.tick_at(t_start_h)
    k1: float  # first tick after it: timing.tick_at(t_end_h); math.inf: to the end
    params: Any  # the kind's parameters, typed (hil_scenarios.faults.KINDS[kind].params)
    #: the row's parameters as written (unparsed: the ``/sim/events`` records carry them)
    raw: Mapping[str, object] = field(default_factory=dict, hash=False)

    def active(self, tick: int | None) -> bool:
        return tick is not None and self.k0 <= tick < self.k1

    def hits(self, node_id: int) -> bool:
        return self.node is None or self.node == node_id


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    source: str  # path of the file it was loaded from
    text: str  # the file's text, recorded in logs
    nodes: tuple[NodeSpec, ...]
    edges: tuple[tuple[int, int], ...]  # undirected edges as (node id, node id), i < j
    estimator: EstimatorSpec
    timing: Timing
    a1: float  # maximum SoC (charging stops there)
    a2: float  # minimum SoC (discharging stops there)
    faults: tuple[Fault, ...] = ()  # the rows as written (see fault_specs)
    warnings: tuple[str, ...] = ()  # e.g. discontinuous load profiles
    # the files the scenario read besides itself (load CSVs): (name as written in it, text),
    # embedded in run logs so that a log rebuilds its scenario anywhere
    files: tuple[tuple[str, str], ...] = ()
    security: SecuritySpec = SecuritySpec()  # [security]: SecOC profile (off by default)
    #: how Est is sent: periodic (every tick) or event-triggered ([communication] table)
    communication: Communication = PERIODIC
    #: ``--duration-h``: the run cut to this horizon (h) without editing the file (None: the
    #: file's ``timing.duration_h``); recorded in the run log's ``run`` metadata
    cut_h: float | None = None
    #: the faults table parsed (one :class:`FaultSpec` per row of :attr:`faults`, in order)
    fault_specs: tuple[FaultSpec, ...] = ()
    #: the ``[plant]`` table: the plant model and its parameters per BESS (default: ideal)
    plant: PlantSpec = IDEAL
    #: the ``[network]`` table: the DC network the BESSs supply (None: none, each converter
    #: delivers its set-point; hil_scenarios/network.py)
    network: NetworkSpec | None = None
    #: the ``[sensors]`` table: each node measures its pack and estimates its own SoC (None:
    #: off, the nodes get the true SoC in Meas; hil_scenarios/sensors.py)
    sensors: SensorSpec | None = None

    @property
    def loss_ticks(self) -> dict[int, float]:
        """Node -> the first tick it is lost from (its earliest ``node_loss``; math.inf:
        never): from that tick on it gets no Meas, supplies no power and nothing it sends
        or is sent passes its bus."""
        out: dict[int, float] = {nid: math.inf for nid in self.node_ids}
        for spec in self.fault_specs:
            if spec.kind == "node_loss" and spec.node in out:
                out[spec.node] = min(out[spec.node], spec.k0)
        return out

    @property
    def node_ids(self) -> list[int]:
        return [n.id for n in self.nodes]

    @property
    def n(self) -> int:
        return len(self.nodes)

    def neighbours(self, node_id: int) -> list[int]:
        """Node ids adjacent to ``node_id`` in the communication graph, sorted."""
        out = [b for a, b in self.edges if a == node_id] + [
            a for a, b in self.edges if b == node_id
        ]
        return sorted(out)
