"""The in-memory form of a scenario, as the loader returns it after validation.

Units: time in hours (the paper's T = 1 hourly scale) unless a name says ``_s`` (seconds);
SoC as a fraction in [0, 1]; power and load as *proportional* power P_i = K_i^E * P~_i, in
SoC per hour ("1/h"). A scenario written in kWh and kW is converted on load
(K_i^E = 1 / capacity_kwh), so everything downstream sees proportional units only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from bms_node.trigger import PERIODIC, Communication
from hil_scenarios.security import SecuritySpec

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


@dataclass(frozen=True)
class Fault:
    """One row of the faults table.

    kind: node_loss (node stops communicating and supplying power from t_start_h on), and
    the kinds later work adds (frame_loss, delay, corrupt, wrong_dlc, frozen_counter, bad_crc,
    babble, stuck_estimate, reboot, spoof). ``params`` keeps the row's other keys.
    """

    kind: str
    t_start_h: float
    t_end_h: float | None = None  # None: until the end of the run
    node: int | None = None
    params: dict[str, object] = field(default_factory=dict)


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
    faults: tuple[Fault, ...] = ()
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
