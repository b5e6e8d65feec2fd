"""The ``[network]`` table of a scenario: the DC resistive network the BESSs supply (issue 30).

The electrical topology is given here and is not the communication graph (``[graph]``). Every
node of the scenario is a bus with its BESS's converter and its local load (the node's load
profile); lines join buses through a resistance. The equations are the simulator's
(bus_sim/plant/network/, docs/plant.md "The DC network", control law in docs/DESIGN.md).

=============== ===========================================================================
key             meaning
=============== ===========================================================================
v_nom           the network's nominal voltage, V (the droop's reference at zero correction)
v_min, v_max    the stated bus voltage limits, V (default 0.9 and 1.1 x v_nom): a bus that
                leaves them is a ``bus_voltage`` event and a count in the summary
droop           every converter's droop: the voltage drop, as a fraction of ``v_nom``, at
                its rating (default 0.05): m_i = droop x v_nom / (rating_i x base_i), V/W
droop_v_per_w   or m_i itself, V/W (not both)
load            the local loads' model: ``"power"`` (the default), ``"current"`` or
                ``"resistance"``; the profile D_i(t) is its power at ``v_nom``
v_load_min      below it a constant-power or constant-current load draws as a resistance
                (continuous there), so the flow has a solution when the converters cannot
                carry the load (default 0.7 x v_nom), V
power_base_w    W per 1/h of proportional power, for the ideal plant in proportional units
                (the thevenin plant's base is its pack's Q x V_nom, a ``units = "kwh"``
                scenario's its capacity: then this key is an error)
lines           ``[[network.lines]]`` rows: ``from``, ``to`` (node ids), ``r_ohm`` (the
                line's loop resistance, Ohm; 0: a tie, the two buses are one)
buses           optional ``[[network.buses]]`` rows overriding ``load`` and the droop of
                one bus: ``node`` (its id), ``load``, ``droop`` or ``droop_v_per_w``
=============== ===========================================================================

Every bad key or value is one :class:`dbc.errors.ScenarioError` line naming the field
(``network.lines[2].r_ohm``), exit code 2 on the command line.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

LoadModel = Literal["power", "current", "resistance"]

KEYS = ("v_nom", "v_min", "v_max", "droop", "droop_v_per_w", "load", "v_load_min",
        "power_base_w", "lines", "buses")  # fmt: skip
LINE_KEYS = ("from", "to", "r_ohm")
BUS_KEYS = ("node", "load", "droop", "droop_v_per_w")
LOAD_MODELS: tuple[LoadModel, ...] = ("power", "current", "resistance")
DEFAULT_DROOP = 0.05
#: The stated limits by default, as fractions of v_nom (bess-hil's choice).
DEFAULT_LIMITS = (0.9, 1.1)
#: Below this fraction of v_nom a constant-power or constant-current load is a resistance.
DEFAULT_LOAD_MIN = 0.7
#: A line's resistance is 0 (a tie) or at least this, Ohm: a smaller one would put the
#: conductance's V^2 G far above the flow's tolerance (docs/plant.md "The DC network").
MIN_R_OHM = 1e-4
MAX_R_OHM = 1e6
MAX_LINES = 10_000
MAX_V = 1e5


@dataclass(frozen=True)
class Line:
    """A line between the buses of nodes ``a`` and ``b`` (ids), loop resistance ``r_ohm``
    (Ohm; 0: a tie)."""

    a: int
    b: int
    r_ohm: float


@dataclass(frozen=True)
class Bus:
    """The bus of node ``node``: its load's model, its converter's droop m (V/W) and
    ``base_w``, W per 1/h of its proportional power."""

    node: int
    load: LoadModel
    m_v_per_w: float
    base_w: float


@dataclass(frozen=True)
class NetworkSpec:
    """The network: voltages in V, one :class:`Bus` per node (node order), the lines in file
    order; ``raw`` is the ``[network]`` table as written."""

    v_nom: float
    v_min: float
    v_max: float
    v_load_min: float
    buses: tuple[Bus, ...]
    lines: tuple[Line, ...]
    raw: Mapping[str, Any] = field(default_factory=dict, hash=False, compare=False)

    @property
    def node_ids(self) -> list[int]:
        return [b.node for b in self.buses]


def _volt(ctx: Any, tbl: Mapping[str, Any], key: str, default: float | None) -> float:
    where = f"network.{key}"
    if key not in tbl:
        if default is None:
            return float(ctx.get(tbl, key, "network"))  # fails: a required key
        return float(default)
    x = ctx.number(tbl[key], where)
    if not 0.0 < x <= MAX_V:
        ctx.fail(where, f"{key} = {x:g} V is outside (0, {MAX_V:g}]")
    return x


def _droop(
    ctx: Any, tbl: Mapping[str, Any], path: str, default: tuple[str, float]
) -> tuple[str, float]:
    """(``droop`` or ``droop_v_per_w``, its value) of ``tbl`` (absent: ``default``)."""
    if "droop" in tbl and "droop_v_per_w" in tbl:
        ctx.fail(f"{path}.droop_v_per_w", "give droop or droop_v_per_w, not both")
    if "droop_v_per_w" in tbl:
        m = ctx.number(tbl["droop_v_per_w"], f"{path}.droop_v_per_w")
        if not 0.0 < m <= 1e6:
            ctx.fail(f"{path}.droop_v_per_w", f"droop_v_per_w = {m:g} is outside (0, 1e6] V/W")
        return "droop_v_per_w", m
    if "droop" in tbl:
        x = ctx.number(tbl["droop"], f"{path}.droop")
        if not 0.0 < x <= 1.0:
            ctx.fail(f"{path}.droop", f"droop = {x:g} is outside (0, 1] (a fraction of v_nom at the rating)")  # fmt: skip
        return "droop", x
    return default


def _bases(
    ctx: Any, tbl: Mapping[str, Any], nodes: Sequence[Any], units: str, plant: Any
) -> list[float]:
    """W per 1/h of each node's proportional power (module docstring, ``power_base_w``)."""
    given = "power_base_w" in tbl
    energies = [getattr(p, "energy_wh", None) for p in plant.params]
    if energies and all(e is not None for e in energies):
        if given:
            ctx.fail("network.power_base_w", f"the {plant.model} plant sets it: Q x V_nom per BESS")
        return [float(e) for e in energies if e is not None]
    if units == "kwh":
        if given:
            ctx.fail("network.power_base_w", 'units = "kwh" sets it: each capacity_kwh x 1000')
        return [1000.0 / float(n.k_e) for n in nodes]
    if not given:
        ctx.fail(
            "network.power_base_w",
            "missing required key: W per 1/h of proportional power (a proportional scenario "
            "on the ideal plant has no capacity in W)",
        )
    base = ctx.number(tbl["power_base_w"], "network.power_base_w")
    if not 0.0 < base <= 1e12:
        ctx.fail("network.power_base_w", f"power_base_w = {base:g} is outside (0, 1e12] W")
    return [base] * len(nodes)


def _lines(ctx: Any, tbl: Mapping[str, Any], ids: Sequence[int]) -> tuple[Line, ...]:
    rows = ctx.array(ctx.get(tbl, "lines", "network"), "network.lines")
    if not 1 <= len(rows) <= MAX_LINES:
        ctx.fail("network.lines", f"a network has 1 to {MAX_LINES} lines, got {len(rows)}")
    known = set(ids)
    out = []
    for k, raw in enumerate(rows):
        path = f"network.lines[{k}]"
        row = ctx.table(raw, path)
        ctx.check_keys(row, path, LINE_KEYS)
        a = ctx.int_(row, "from", path)
        b = ctx.int_(row, "to", path)
        for key, nid in (("from", a), ("to", b)):
            if nid not in known:
                ctx.fail(f"{path}.{key}", f"node {nid} is not a node of the scenario")
        if a == b:
            ctx.fail(f"{path}.to", f"a line joins two buses, got {a} to {b}")
        r = ctx.num(row, "r_ohm", path)
        if r != 0.0 and not MIN_R_OHM <= r <= MAX_R_OHM:
            ctx.fail(
                f"{path}.r_ohm",
                f"r_ohm = {r:g} is outside [{MIN_R_OHM:g}, {MAX_R_OHM:g}] Ohm (0: a tie, the "
                "buses are one)",
            )
        out.append(Line(a, b, r))
    return tuple(out)


def parse_network(
    ctx: Any, data: Mapping[str, Any], nodes: Sequence[Any], units: str, plant: Any
) -> NetworkSpec | None:
    """The ``[network]`` table of ``data`` (absent: None, no network), checked."""
    if "network" not in data:
        return None
    tbl = ctx.table(data["network"], "network")
    ctx.check_keys(tbl, "network", KEYS)
    v_nom = _volt(ctx, tbl, "v_nom", None)
    v_min = _volt(ctx, tbl, "v_min", DEFAULT_LIMITS[0] * v_nom)
    v_max = _volt(ctx, tbl, "v_max", DEFAULT_LIMITS[1] * v_nom)
    if not v_min < v_nom < v_max:
        field_ = "network.v_min" if v_min >= v_nom else "network.v_max"
        ctx.fail(field_, f"v_min = {v_min:g} V < v_nom = {v_nom:g} V < v_max = {v_max:g} V fails")
    v_load = _volt(ctx, tbl, "v_load_min", DEFAULT_LOAD_MIN * v_nom)
    if v_load > v_nom:
        ctx.fail("network.v_load_min", f"v_load_min = {v_load:g} V is above v_nom = {v_nom:g} V")
    droop = _droop(ctx, tbl, "network", ("droop", DEFAULT_DROOP))
    load = ctx.str_(tbl, "load", "network", "power")
    load = ctx.choice(load, LOAD_MODELS, "network.load", "load model")
    ids = [n.id for n in nodes]
    bases = _bases(ctx, tbl, nodes, units, plant)
    own: dict[int, tuple[str, tuple[str, float]]] = {}
    for k, raw in enumerate(ctx.array(tbl.get("buses", []), "network.buses")):
        path = f"network.buses[{k}]"
        row = ctx.table(raw, path)
        ctx.check_keys(row, path, BUS_KEYS)
        nid = ctx.int_(row, "node", path)
        if nid not in ids:
            ctx.fail(f"{path}.node", f"node {nid} is not a node of the scenario")
        if nid in own:
            ctx.fail(f"{path}.node", f"bus {nid} is given twice")
        kind = ctx.choice(ctx.str_(row, "load", path, load), LOAD_MODELS, f"{path}.load", "load model")  # fmt: skip
        own[nid] = (kind, _droop(ctx, row, path, droop))
    buses = []
    for i, node in enumerate(nodes):
        kind, (how, value) = own.get(node.id, (load, droop))
        m = value if how == "droop_v_per_w" else value * v_nom / (float(node.rating) * bases[i])
        buses.append(Bus(node.id, kind, m, bases[i]))  # type: ignore[arg-type]
    return NetworkSpec(
        v_nom=v_nom,
        v_min=v_min,
        v_max=v_max,
        v_load_min=v_load,
        buses=tuple(buses),
        lines=_lines(ctx, tbl, ids),
        raw=dict(tbl),
    )
