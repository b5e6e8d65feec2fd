"""The faults table of a scenario: the one table of fault kinds (attacks included), their
parameters, and the parse of ``[[faults]]`` rows into typed specs, once, at load.

:data:`KINDS` (a :class:`hil_scenarios.registry.Registry`) holds one :class:`FaultKind` per
kind: its parameters (the fields of its frozen dataclass below, e.g. :class:`FrameLoss`: the
TOML keys, their types and defaults), whether it must name a node, whether it is an attack, and
the function that reads and range-checks a row's parameters. :func:`parse_faults` turns the
rows into :class:`hil_scenarios.model.FaultSpec` (window in hours and in ticks from
:meth:`hil_scenarios.model.Timing.tick_at`) on :attr:`Scenario.fault_specs`; every bad key or
value is one :class:`dbc.errors.ScenarioError` line naming ``faults[i].<key>``. What each kind
does to the frames is the simulator's (bus_sim/faults/kinds.py, bus_sim/faults/attacks.py,
bus_sim/runners/wire_faults.py): it reads the specs and parses nothing.

=============== ============================================================================
kind            parameters (default)
=============== ============================================================================
node_loss       (none; ``node`` required)
frame_loss      ``rate`` (required, in [0, 1)), ``seed`` (0)
reboot          (none; ``node`` required)
stuck_estimate  ``power``, ``soc`` (the node's last Est values; within the DBC's Est range)
frozen_counter  ``messages`` (["Est"]; of Est, Cmd, Diag)
bad_crc         ``messages``, ``rate`` (1), ``seed`` (0), ``mask`` (0xFF, 1..0xFF)
corrupt         ``messages``, ``rate`` (1), ``seed`` (0), ``bits`` (1, 1..64)
wrong_dlc       ``messages``, ``rate`` (1), ``seed`` (0), ``dlc`` (6, 0..7)
delay           ``ticks`` (1, 0..14), ``jitter`` (0, ticks + jitter <= 14), ``seed`` (0)
babble          ``id`` (0x080, 0..0x7FF), ``count`` (20, 1..1000), ``data`` (hex, 8 x FF)
spoof           ``as_node`` (required: another node), ``crc`` ("own" or "valid")
wire_error      ``rate`` (1), ``seed`` (0), ``messages`` (none: every frame)
forge           ``messages`` (["Est"]; of Est, Cmd, Meas, Sync, Diag, Heartbeat), ``power``,
                ``soc``, ``offset`` (0), ``count`` (1, 1..100), ``seed`` (0),
                ``max_xi_power``, ``max_xi_soc`` (0..4.094; need "Diag" in messages)
replay          ``messages`` (["Est"]; of Est, Cmd, Meas, Sync), ``ticks_back`` (1, 1..1000),
                ``earlier_run`` (false)
compromised     ``power_offset`` (0), ``soc_offset`` (0), ``as_node`` (a neighbour)
stuck           ``signal`` (required: voltage, current or load), ``value`` (none: the value
                measured at the window's first tick; within the signal's frame range)
drift           ``signal`` (required), ``rate`` (required: the signal's unit per hour,
                within +-1000)
dropout         ``signal`` (required): SNA in its frame, the node holds its last value
=============== ============================================================================

The sensor kinds (``stuck``, ``drift``, ``dropout``: :func:`sensor_kinds`) change what the
simulator's sensors send (bus_sim/faults/sensors.py) and so need ``[sensors]`` on: without it
the loader refuses them in one line (:func:`check_sensor_faults`).

Seeds are integers in [0, 2^63 - 1]; numbers are finite (NaN and infinity are outside every
range). A kind another part adds later registers its :class:`FaultKind` in :data:`KINDS`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, fields
from typing import Any, NoReturn

from hil_scenarios import limits
from hil_scenarios.model import Fault, FaultSpec, Scenario, Timing
from hil_scenarios.registry import Registry

#: The messages with E2E fields a node-side fault may change.
MESSAGES = ("Est", "Cmd", "Diag")
#: The messages ``forge`` may forge; ``replay`` takes the same but Diag and Heartbeat.
ATTACK_MESSAGES = ("Est", "Cmd", "Meas", "Sync", "Diag", "Heartbeat")
REPLAY_MESSAGES = ("Est", "Cmd", "Meas", "Sync")
#: Delays up to 14 ticks: the alive counter repeats every 16.
MAX_DELAY_TICKS = 14
MAX_BABBLE = 1000
#: Forged frames per tick at most.
MAX_COUNT = 100
#: The largest ``ticks_back`` of a replay (the ticks of wire frames the attacker keeps).
MAX_TICKS_BACK = 1000
#: Seeds: non-negative, as numpy's SeedSequence takes them, and at most 2^63 - 1.
MAX_SEED = 2**63 - 1
#: The keys of a row besides its kind's parameters.
ROW_KEYS = ("kind", "node", "t_h", "t_start_h", "t_end_h")


# ---- each kind's parameters, typed ----------------------------------------------------------


@dataclass(frozen=True)
class NodeLoss:
    """The node stops communicating and supplying power from the start on."""


@dataclass(frozen=True)
class FrameLoss:
    rate: float  # probability that a frame is lost, [0, 1)
    seed: int = 0


@dataclass(frozen=True)
class Reboot:
    """A CANopen NMT reset of the node at the first tick of the window."""


@dataclass(frozen=True)
class StuckEstimate:
    power: float | None = None  # None: the node's last Est value before the window
    soc: float | None = None


@dataclass(frozen=True)
class FrozenCounter:
    messages: tuple[str, ...] = ("Est",)


@dataclass(frozen=True)
class BadCrc:
    messages: tuple[str, ...] = ("Est",)
    rate: float = 1.0
    seed: int = 0
    mask: int = 0xFF


@dataclass(frozen=True)
class Corrupt:
    messages: tuple[str, ...] = ("Est",)
    rate: float = 1.0
    seed: int = 0
    bits: int = 1


@dataclass(frozen=True)
class WrongDlc:
    messages: tuple[str, ...] = ("Est",)
    rate: float = 1.0
    seed: int = 0
    dlc: int = 6


@dataclass(frozen=True)
class Delay:
    ticks: int = 1
    jitter: int = 0
    seed: int = 0


@dataclass(frozen=True)
class Babble:
    id: int = 0x080
    count: int = 20
    data: bytes = b"\xff" * 8


@dataclass(frozen=True)
class Spoof:
    as_node: int
    crc: str = "own"  # "own" (unchanged) or "valid" (recomputed for the victim's id)


@dataclass(frozen=True)
class WireError:
    rate: float = 1.0  # per transmission attempt (the wire refuses 1: runners/wire_faults.py)
    seed: int = 0
    messages: tuple[str, ...] | None = None  # None: every kind (with node: the node's frames)


@dataclass(frozen=True)
class Forge:
    messages: tuple[str, ...] = ("Est",)
    power: float | None = None  # None: the victim's last genuine value
    soc: float | None = None
    offset: float = 0.0
    count: int = 1
    seed: int = 0
    max_xi_power: float | None = None  # a forged Diag's MaxXiPower (None: the victim's last)
    max_xi_soc: float | None = None


@dataclass(frozen=True)
class Replay:
    messages: tuple[str, ...] = ("Est",)
    ticks_back: int = 1
    earlier_run: bool = False


@dataclass(frozen=True)
class Compromised:
    power_offset: float = 0.0
    soc_offset: float = 0.0
    as_node: int | None = None  # a neighbour whose Est it also sends under its key


#: The measured signals a sensor fault acts on -> (DBC message, signal), for the ranges.
SENSOR_SIGNALS = {
    "voltage": ("Sense", "PackVoltage"),
    "current": ("Sense", "PackCurrent"),
    "load": ("Meas", "Load"),
}
#: |rate| of a ``drift`` at most, the signal's unit per hour (V/h, A/h, 1/h per hour).
MAX_DRIFT_RATE = 1000.0


@dataclass(frozen=True)
class Stuck:
    signal: str  # voltage, current or load
    value: float | None = None  # None: the value measured at the window's first tick


@dataclass(frozen=True)
class Drift:
    signal: str
    rate: float  # the signal's unit per hour, added as rate x (t - t_start)


@dataclass(frozen=True)
class Dropout:
    signal: str  # not available (SNA) in its frame over the window


# ---- the table -------------------------------------------------------------------------------


@dataclass(frozen=True)
class FaultKind:
    """One fault kind: its parameters (the fields of ``params``), how a row's values become
    them (``parse``: range checks, one-line errors), and whether the row must name a node."""

    name: str
    params: type  # a frozen dataclass; its field names are the kind's TOML keys
    parse: Callable[[Row], Any]
    needs_node: bool = False
    attack: bool = False  # an attack on the estimators' frames (docs/secoc.md)
    sensor: bool = False  # a fault of the simulator's sensors (needs ``[sensors]``)

    @property
    def param_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in fields(self.params))


class Row:
    """One row's parameters while its kind reads them (``p``: the row's keys besides
    :data:`ROW_KEYS`, as written); every reader raises one ScenarioError line naming
    ``faults[i].<key>``."""

    def __init__(
        self,
        ctx: Any,
        index: int,
        kind: str,
        params: dict[str, Any],
        node: int | None,
        ids: Sequence[int],
        edges: Iterable[tuple[int, int]],
    ) -> None:
        self.ctx = ctx
        self.where = f"faults[{index}]"
        self.kind = kind
        self.p = params
        self.node = node
        self.ids = tuple(ids)
        self.edges = tuple(edges)

    def fail(self, key: str, reason: str) -> NoReturn:
        self.ctx.fail(f"{self.where}.{key}", reason)  # raises ScenarioError
        raise AssertionError("unreachable")  # pragma: no cover

    def number(self, key: str, default: Any, lo: float, hi: float, integer: bool = False) -> Any:
        """The value of ``key`` (``default`` when absent), a number (an integer) in [lo, hi]."""
        v = self.p.get(key, default)
        ok = isinstance(v, int) if integer else isinstance(v, (int, float))
        if isinstance(v, bool) or not ok:
            self.fail(key, f"expected {'an integer' if integer else 'a number'}, got {v!r}")
        if not lo <= v <= hi:
            show = str if integer else "{:g}".format
            self.fail(key, f"{show(v)} is outside [{show(lo)}, {show(hi)}]")
        return v

    def real(self, key: str, default: float, lo: float, hi: float) -> float:
        return float(self.number(key, default, lo, hi))

    def optional(self, key: str, lo: float, hi: float) -> float | None:
        """A number in [lo, hi] when the row gives ``key``, else None."""
        return float(self.number(key, 0.0, lo, hi)) if key in self.p else None

    def integer(self, key: str, default: int, lo: int, hi: int) -> int:
        return self.number(key, default, lo, hi, integer=True)

    def seed(self) -> int:
        return self.integer("seed", 0, 0, MAX_SEED)

    def rate(self) -> float:
        """``rate``: probability per frame, default 1."""
        return self.real("rate", 1.0, 0.0, 1.0)

    def messages(self, choices: tuple[str, ...]) -> tuple[str, ...]:
        """``messages``: a name or a non-empty list of ``choices`` (default ["Est"])."""
        msgs = self.p.get("messages", ["Est"])
        if isinstance(msgs, str):
            msgs = [msgs]
        if not isinstance(msgs, list) or not msgs or any(m not in choices for m in msgs):
            self.fail("messages", f"expected a list of {', '.join(choices)}, got {msgs!r}")
        return tuple(msgs)

    def neighbours(self, node_id: int | None) -> list[int]:
        return sorted([b for a, b in self.edges if a == node_id] +
                      [a for a, b in self.edges if b == node_id])  # fmt: skip


def estimate_range(name: str) -> tuple[float, float]:
    """(lowest, highest) value the DBC's Est signal ``name`` carries (dbc/layout.py)."""
    sig = limits.signal("Est", name)
    return sig.minimum, sig.maximum


def _node_loss(row: Row) -> NodeLoss:
    return NodeLoss()


def _reboot(row: Row) -> Reboot:
    return Reboot()


def _frame_loss(row: Row) -> FrameLoss:
    if "rate" not in row.p:
        row.fail("rate", "missing required key: the probability that a frame is lost")
    rate = row.real("rate", 0.0, 0.0, 1.0)
    if rate == 1.0:
        row.fail("rate", "1 loses every frame but Sync: use node_loss, or a rate below 1")
    return FrameLoss(rate=rate, seed=row.seed())


def _stuck_estimate(row: Row) -> StuckEstimate:
    power = row.optional("power", *estimate_range("PowerEstimate"))
    soc = row.optional("soc", *estimate_range("SocEstimate"))
    return StuckEstimate(power=power, soc=soc)


def _frozen_counter(row: Row) -> FrozenCounter:
    return FrozenCounter(messages=row.messages(MESSAGES))


def _bad_crc(row: Row) -> BadCrc:
    msgs, rate, seed = row.messages(MESSAGES), row.rate(), row.seed()
    return BadCrc(msgs, rate, seed, mask=row.integer("mask", 0xFF, 1, 0xFF))


def _corrupt(row: Row) -> Corrupt:
    msgs, rate, seed = row.messages(MESSAGES), row.rate(), row.seed()
    return Corrupt(msgs, rate, seed, bits=row.integer("bits", 1, 1, 64))


def _wrong_dlc(row: Row) -> WrongDlc:
    msgs, rate, seed = row.messages(MESSAGES), row.rate(), row.seed()
    return WrongDlc(msgs, rate, seed, dlc=row.integer("dlc", 6, 0, 7))


def _delay(row: Row) -> Delay:
    seed = row.seed()
    ticks = row.integer("ticks", 1, 0, MAX_DELAY_TICKS)
    jitter = row.integer("jitter", 0, 0, MAX_DELAY_TICKS - ticks)
    return Delay(ticks=ticks, jitter=jitter, seed=seed)


def _babble(row: Row) -> Babble:
    fid = row.integer("id", 0x080, 0, 0x7FF)
    count = row.integer("count", 20, 1, MAX_BABBLE)
    text = row.p.get("data", "FF" * 8)
    try:
        data = bytes.fromhex(str(text))
    except ValueError:
        row.fail("data", f"expected hex bytes, got {text!r}")
    if len(data) > 8:
        row.fail("data", f"{len(data)} bytes; a classic CAN frame holds 8")
    return Babble(id=fid, count=count, data=data)


def _spoof(row: Row) -> Spoof:
    if "as_node" not in row.p:
        row.fail("as_node", "missing required key: the node whose id the spoof carries")
    victim = row.integer("as_node", 0, 1, 127)
    if victim not in row.ids or victim == row.node:
        row.fail("as_node", f"node {victim} must be another node of the scenario")
    crc = row.p.get("crc", "own")
    if crc not in ("own", "valid"):
        row.fail("crc", f"expected 'own' or 'valid', got {crc!r}")
    return Spoof(as_node=victim, crc=crc)


def _wire_error(row: Row) -> WireError:
    msgs = row.messages(MESSAGES) if "messages" in row.p else None
    return WireError(rate=row.rate(), seed=row.seed(), messages=msgs)


def _forge(row: Row) -> Forge:
    from bms_node.node import MAX_XI_LIMIT  # the MaxXi signals' range, as the node sends them

    msgs = row.messages(ATTACK_MESSAGES)
    power = row.optional("power", -5.0, 5.0)
    soc = row.optional("soc", -5.0, 5.0)
    xi = {}
    for key in ("max_xi_power", "max_xi_soc"):
        xi[key] = row.optional(key, 0.0, MAX_XI_LIMIT)
        if xi[key] is not None and "Diag" not in msgs:
            row.fail(key, 'the MaxXi of a forged Diag: add "Diag" to messages')
    return Forge(
        messages=msgs,
        power=power,
        soc=soc,
        offset=row.real("offset", 0.0, -5.0, 5.0),
        count=row.integer("count", 1, 1, MAX_COUNT),
        seed=row.seed(),
        **xi,
    )


def _replay(row: Row) -> Replay:
    msgs = row.messages(REPLAY_MESSAGES)
    back = row.integer("ticks_back", 1, 1, MAX_TICKS_BACK)
    early = row.p.get("earlier_run", False)
    if not isinstance(early, bool):
        row.fail("earlier_run", f"expected true or false, got {early!r}")
    return Replay(messages=msgs, ticks_back=back, earlier_run=early)


def _compromised(row: Row) -> Compromised:
    power = row.real("power_offset", 0.0, -5.0, 5.0)
    soc = row.real("soc_offset", 0.0, -5.0, 5.0)
    victim = None
    if "as_node" in row.p:
        victim = row.integer("as_node", 0, 1, 127)
        if victim not in row.neighbours(row.node):
            row.fail("as_node", f"node {victim} is not a neighbour of node {row.node}")
    return Compromised(power_offset=power, soc_offset=soc, as_node=victim)


def _signal(row: Row) -> str:
    """``signal``: which measured value the sensor fault acts on (required)."""
    names = tuple(SENSOR_SIGNALS)
    if "signal" not in row.p:
        row.fail("signal", f"missing required key: the measured value ({', '.join(names)})")
    sig = row.p["signal"]
    if sig not in names:
        row.fail("signal", f"expected one of {', '.join(names)}, got {sig!r}")
    return str(sig)


def _stuck(row: Row) -> Stuck:
    sig = _signal(row)
    frame = limits.signal(*SENSOR_SIGNALS[sig])
    return Stuck(signal=sig, value=row.optional("value", frame.minimum, frame.maximum))


def _drift(row: Row) -> Drift:
    sig = _signal(row)
    if "rate" not in row.p:
        row.fail("rate", "missing required key: the drift per hour, in the signal's unit")
    return Drift(signal=sig, rate=row.real("rate", 0.0, -MAX_DRIFT_RATE, MAX_DRIFT_RATE))


def _dropout(row: Row) -> Dropout:
    return Dropout(signal=_signal(row))


#: The one table of fault kinds, in the order the format lists them.
KINDS: Registry[FaultKind] = Registry("fault kind")
for _kind in (
    FaultKind("node_loss", NodeLoss, _node_loss, needs_node=True),
    FaultKind("frame_loss", FrameLoss, _frame_loss),
    FaultKind("delay", Delay, _delay),
    FaultKind("corrupt", Corrupt, _corrupt),
    FaultKind("wrong_dlc", WrongDlc, _wrong_dlc),
    FaultKind("frozen_counter", FrozenCounter, _frozen_counter),
    FaultKind("bad_crc", BadCrc, _bad_crc),
    FaultKind("babble", Babble, _babble),
    FaultKind("stuck_estimate", StuckEstimate, _stuck_estimate, needs_node=True),
    FaultKind("reboot", Reboot, _reboot, needs_node=True),
    FaultKind("spoof", Spoof, _spoof, needs_node=True),
    FaultKind("wire_error", WireError, _wire_error),
    FaultKind("forge", Forge, _forge, needs_node=True, attack=True),
    FaultKind("replay", Replay, _replay, attack=True),
    FaultKind("compromised", Compromised, _compromised, needs_node=True, attack=True),
    FaultKind("stuck", Stuck, _stuck, sensor=True),
    FaultKind("drift", Drift, _drift, sensor=True),
    FaultKind("dropout", Dropout, _dropout, sensor=True),
):
    KINDS.register(_kind)
del _kind


def kind_names() -> tuple[str, ...]:
    """Every fault kind, attacks included."""
    return KINDS.names()


def params_of(kind: str) -> tuple[str, ...]:
    """The parameters fault ``kind`` takes (besides :data:`ROW_KEYS`); () for an unknown kind."""
    decl = KINDS.get(kind)
    return decl.param_names if decl is not None else ()


def attack_kinds() -> tuple[str, ...]:
    return tuple(k.name for k in KINDS.values() if k.attack)


def sensor_kinds() -> tuple[str, ...]:
    """The kinds that act on the simulator's sensors (``[sensors]`` on)."""
    return tuple(k.name for k in KINDS.values() if k.sensor)


#: Snapshots of the table for readers that want plain values (the built-in kinds).
FAULT_KINDS: tuple[str, ...] = kind_names()
FAULT_PARAMS: dict[str, tuple[str, ...]] = {k: params_of(k) for k in FAULT_KINDS}
ATTACK_KINDS: tuple[str, ...] = attack_kinds()
FAULTS_NEEDING_NODE: tuple[str, ...] = tuple(k.name for k in KINDS.values() if k.needs_node)
SENSOR_KINDS: tuple[str, ...] = sensor_kinds()


# ---- the parse -------------------------------------------------------------------------------


def parse_faults(
    ctx: Any,
    rows: Any,
    ids: Sequence[int],
    edges: Iterable[tuple[int, int]],
    timing: Timing,
) -> tuple[tuple[Fault, ...], tuple[FaultSpec, ...]]:
    """The ``faults`` array of a scenario (``ctx``: the loader's context, for one-line
    errors): every row checked (kind, keys, node, window, parameters) and parsed once, as
    (the rows as written, their specs)."""
    items = ctx.array(rows, "faults")
    edges = tuple(edges)
    out_rows: list[Fault] = []
    out_specs: list[FaultSpec] = []
    for i, item in enumerate(items):
        row, spec = parse_row(ctx, i, item, ids, edges, timing)
        out_rows.append(row)
        out_specs.append(spec)
    return tuple(out_rows), tuple(out_specs)


def parse_row(
    ctx: Any,
    index: int,
    item: Any,
    ids: Sequence[int],
    edges: Iterable[tuple[int, int]],
    timing: Timing,
) -> tuple[Fault, FaultSpec]:
    """Row ``faults[index]``: the row as written and its spec."""
    path = f"faults[{index}]"
    tbl = ctx.table(item, path)
    kind = ctx.choice(ctx.str_(tbl, "kind", path), KINDS.names(), f"{path}.kind", "fault kind")
    decl = KINDS[kind]
    takes = decl.param_names
    params: dict[str, object] = {}
    for key in tbl:
        if key in ROW_KEYS:
            continue
        if key not in takes:
            ctx.fail(f"{path}.{key}", ctx.unknown(key, (*ROW_KEYS, *takes), f"{kind} parameter"))
        params[key] = tbl[key]
    node = None
    if "node" in tbl:
        node = ctx.int_(tbl, "node", path)
        if node not in ids:
            ctx.fail(f"{path}.node", f"node {node} is not one of the nodes")
    elif decl.needs_node:
        ctx.fail(f"{path}.node", f"missing required key: a {kind} fault names a node")
    t0, t1 = _window(ctx, tbl, path, timing.duration_h)
    typed = decl.parse(Row(ctx, index, kind, params, node, ids, edges))
    spec = FaultSpec(
        index=index,
        kind=kind,
        node=node,
        t_start_h=t0,
        t_end_h=t1,
        k0=timing.tick_at(t0),
        k1=math.inf if t1 is None else timing.tick_at(t1),
        params=typed,
        raw=dict(params),
    )
    return Fault(kind=kind, t_start_h=t0, t_end_h=t1, node=node, params=params), spec


def check_sensor_faults(ctx: Any, specs: Iterable[FaultSpec], sensors: Any) -> None:
    """Refuse (one line naming the row) a sensor fault of a scenario without ``[sensors]``."""
    if sensors is not None:
        return
    wanted = set(sensor_kinds())
    for spec in specs:
        if spec.kind in wanted:
            ctx.fail(
                f"faults[{spec.index}].kind",
                f"a {spec.kind} fault acts on the BMS's sensors, which send nothing without "
                '[sensors] (a physical plant, [plant] model = "thevenin", with [sensors] on)',
            )


def _window(ctx: Any, tbl: dict, path: str, dur: float) -> tuple[float, float | None]:
    """(start, end or None) of a row, h, within the run [0, dur]."""
    if "t_h" in tbl and "t_start_h" in tbl:
        ctx.fail(f"{path}.t_start_h", "give t_h or t_start_h, not both")
    if "t_h" not in tbl and "t_start_h" not in tbl:
        ctx.fail(f"{path}.t_start_h", "missing required key (or t_h)")
    t_key = "t_h" if "t_h" in tbl else "t_start_h"
    t0 = ctx.num(tbl, t_key, path)
    if not 0.0 <= t0 < dur:
        ctx.fail(f"{path}.{t_key}", f"{t_key} = {t0:g} h is outside the run [0, {dur:g}) h")
    t1 = None
    if "t_end_h" in tbl:
        t1 = ctx.num(tbl, "t_end_h", path)
        if not t0 < t1 <= dur:
            ctx.fail(
                f"{path}.t_end_h",
                f"t_end_h = {t1:g} h must be after the start {t0:g} h "
                f"and within the run (<= {dur:g} h)",
            )
    return t0, t1


# ---- specs the run adds ----------------------------------------------------------------------


def of_kinds(scenario: Scenario, kinds: Iterable[str] | None = None) -> list[FaultSpec]:
    """The scenario's specs of ``kinds`` (default: all), in table order."""
    specs = scenario.fault_specs
    if kinds is None:
        return list(specs)
    wanted = set(kinds)
    return [s for s in specs if s.kind in wanted]


def with_node_losses(scenario: Scenario, losses: Iterable[tuple[int, float]]) -> Scenario:
    """``scenario`` with a ``node_loss`` row and spec from ``t_h`` for each ``(node, t_h)`` of
    ``losses`` whose node has no ``node_loss`` fault yet (the verdict's detected losses:
    the metrics then leave out each re-convergence as for a scripted Case 3 loss)."""
    scripted = {f.node for f in scenario.faults if f.kind == "node_loss"}
    extra = [(int(node), float(t_h)) for node, t_h in losses if int(node) not in scripted]
    if not extra:
        return scenario
    rows = list(scenario.faults)
    specs = list(scenario.fault_specs)
    timing = scenario.timing
    for node, t_h in extra:
        specs.append(FaultSpec(index=len(rows), kind="node_loss", node=node, t_start_h=t_h,
                               t_end_h=None, k0=timing.tick_at(t_h), k1=math.inf,
                               params=NodeLoss()))  # fmt: skip
        rows.append(Fault(kind="node_loss", t_start_h=t_h, node=node))
    return dataclasses.replace(scenario, faults=tuple(rows), fault_specs=tuple(specs))
