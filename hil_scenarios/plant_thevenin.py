"""The ``thevenin`` plant model's parameters: declaration, types and checks (scenario layer).

A pack of ``n_series`` x ``n_parallel`` identical cells behind a DC/DC converter; the cell is an
equivalent circuit of OCV(SoC), a series resistance R0(SoC) and one or two RC branches
(R_k(SoC), C_k(SoC)), at the fixed temperature ``temperature_c`` its tables hold. The equations
are bus_sim/plant/models/thevenin.py. Keys of ``[plant]`` (``model = "thevenin"``):

================ ======================================================================
key              meaning (default: the parameter set's, hil_scenarios/plant_sets.py)
================ ======================================================================
parameter_set    the set the other keys default to (``ecm_example``)
substeps         plant sub-steps per tick (10): the current is held over each
temperature_c    the fixed temperature, degC, its tables hold (another one needs tables)
capacity_ah      cell capacity Q_cell, Ah (pack Q = n_parallel x Q_cell)
n_series         cells in series (1); n_parallel: strings in parallel (1)
v_nom            the pack's fixed nominal voltage V_nom, V (n_series x v_cell_nom)
v_cell_nom       nominal cell voltage, V, for the default v_nom
ocv              cell OCV, V: a number, or ``{ soc = [...], values = [...] }``
r0               cell series resistance, Ohm: a number or a SoC table
rc               0 to 2 branches ``[{ r = ..., c = ... }]``: Ohm and F, numbers or SoC tables
eta_charge       coulombic efficiency on charge, (0, 1]
v_min, v_max     cell cut-off voltages, V (the plant derates at them)
i_max            cell current limit, A, either sign (the plant derates at it)
converter        ``{ tau_s = 0, ramp_w_per_s = ... }``: first-order lag toward the set-point
                 (time constant, s; 0: none) and ramp limit (W/s at the pack; absent: none)
================ ======================================================================

The link to the paper's proportional units (1/h), per BESS: the converter delivers
P~ [W] = P [1/h] x Q [Ah] x V_nom [V] at the pack terminals, and the SoC follows
dE/dt [1/h] = -I [A] / Q [Ah] (times eta_charge when charging). A node may override
``capacity_ah``, ``n_series``, ``n_parallel``, ``v_nom``, ``eta_charge``, ``r0``, ``rc``,
``ocv`` and ``converter`` in its own ``plant = {...}`` table. With ``units = "kwh"`` a node's
``capacity_kwh`` must be its pack's Q x V_nom / 1000.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from hil_scenarios.plant_decl import PlantModelDecl, PlantRow
from hil_scenarios.plant_sets import SETS

DEFAULT_SUBSTEPS = 10
MAX_SUBSTEPS = 1000
MAX_CELLS = 10_000
MAX_BRANCHES = 2
MAX_TABLE = 1000
#: The longest converter time constant, s.
MAX_TAU_S = 3600.0

KEYS = ("parameter_set", "substeps", "temperature_c", "capacity_ah", "n_series", "n_parallel",
        "v_nom", "v_cell_nom", "ocv", "r0", "rc", "eta_charge", "v_min", "v_max", "i_max",
        "converter")  # fmt: skip
NODE_KEYS = ("capacity_ah", "n_series", "n_parallel", "v_nom", "eta_charge", "r0", "rc", "ocv",
             "converter")  # fmt: skip
CONVERTER_KEYS = ("tau_s", "ramp_w_per_s")
TABLE_KEYS = ("soc", "values")


@dataclass(frozen=True)
class SocTable:
    """A function of SoC: linear between the points, held beyond the ends; one point is a
    constant. ``soc`` strictly increasing in [0, 1]."""

    soc: tuple[float, ...]
    values: tuple[float, ...]

    @classmethod
    def constant(cls, value: float) -> SocTable:
        return cls((0.0,), (float(value),))


@dataclass(frozen=True)
class RcBranch:
    r: SocTable  # cell resistance, Ohm
    c: SocTable  # cell capacitance, F


@dataclass(frozen=True)
class Converter:
    tau_s: float = 0.0  # first-order lag toward the set-point, s (0: none)
    ramp_w_per_s: float | None = None  # |dP~/dt| limit at the pack, W/s (None: none)


@dataclass(frozen=True)
class TheveninParams:
    """One BESS's Thevenin pack and converter (cell values; the pack's are properties)."""

    parameter_set: str
    substeps: int
    temperature_c: float
    capacity_ah: float  # cell, Ah
    n_series: int
    n_parallel: int
    v_nom: float  # pack nominal voltage V_nom, V
    ocv: SocTable  # cell, V
    r0: SocTable  # cell, Ohm
    rc: tuple[RcBranch, ...]
    eta_charge: float
    v_min: float  # cell, V
    v_max: float  # cell, V
    i_max: float  # cell, A
    converter: Converter = Converter()

    @property
    def q_ah(self) -> float:
        """Pack capacity Q, Ah."""
        return self.capacity_ah * self.n_parallel

    @property
    def energy_wh(self) -> float:
        """Q x V_nom, Wh: what one unit of proportional power (1/h) is in W."""
        return self.q_ah * self.v_nom


def _table(row: PlantRow, value: Any, field: str, what: str, low: float, strict: bool) -> SocTable:
    ctx = row.ctx

    def check(x: float, where: str) -> float:
        if x < low or (strict and x == low):
            bound = f"above {low:g}" if strict else f"at least {low:g}"
            ctx.fail(where, f"{what} = {x:g} must be {bound}")
        return x

    if not isinstance(value, dict):
        return SocTable.constant(check(ctx.number(value, field), field))
    ctx.check_keys(value, field, TABLE_KEYS)
    socs = ctx.array(ctx.get(value, "soc", field), f"{field}.soc")
    vals = ctx.array(ctx.get(value, "values", field), f"{field}.values")
    if not 1 <= len(socs) <= MAX_TABLE:
        ctx.fail(f"{field}.soc", f"a table has 1 to {MAX_TABLE} points, got {len(socs)}")
    if len(vals) != len(socs):
        ctx.fail(f"{field}.values", f"{len(vals)} values for {len(socs)} soc points")
    s = [ctx.number(x, f"{field}.soc[{k}]") for k, x in enumerate(socs)]
    v = [check(ctx.number(x, f"{field}.values[{k}]"), f"{field}.values[{k}]") for k, x in enumerate(vals)]  # fmt: skip
    for k, x in enumerate(s):
        if not 0.0 <= x <= 1.0:
            ctx.fail(f"{field}.soc[{k}]", f"soc = {x:g} is outside [0, 1]")
        if k and x <= s[k - 1]:
            ctx.fail(f"{field}.soc[{k}]", "soc points must increase strictly")
    return SocTable(tuple(s), tuple(v))


def _number(row: PlantRow, key: str, low: float, high: float = math.inf, strict=True) -> float:
    ctx = row.ctx
    field = row.field(key)
    x = ctx.number(ctx.get(row.table, key, "plant"), field)
    if x < low or (strict and x == low) or x > high:
        if math.isinf(high):
            ctx.fail(field, f"{key} = {x:g} must be {'above' if strict else 'at least'} {low:g}")
        lo = f"({low:g}" if strict else f"[{low:g}"
        ctx.fail(field, f"{key} = {x:g} is outside {lo}, {high:g}]")
    return x


def _count(row: PlantRow, key: str, default: int, top: int) -> int:
    ctx = row.ctx
    if key not in row.table:
        return default
    field = row.field(key)
    n = ctx.integer(row.table[key], field)
    if not 1 <= n <= top:
        ctx.fail(field, f"{key} = {n} is outside 1 .. {top}")
    return n


def _converter(row: PlantRow) -> Converter:
    ctx = row.ctx
    if "converter" not in row.table:
        return Converter()
    field = row.field("converter")
    tbl = ctx.table(row.table["converter"], field)
    ctx.check_keys(tbl, field, CONVERTER_KEYS)
    tau = ctx.num(tbl, "tau_s", field, 0.0)
    if not 0.0 <= tau <= MAX_TAU_S:
        ctx.fail(f"{field}.tau_s", f"tau_s = {tau:g} is outside [0, {MAX_TAU_S:g}] s")
    ramp = None
    if "ramp_w_per_s" in tbl:
        ramp = ctx.positive(ctx.num(tbl, "ramp_w_per_s", field), f"{field}.ramp_w_per_s")
    return Converter(tau_s=tau, ramp_w_per_s=ramp)


def _rc(row: PlantRow) -> tuple[RcBranch, ...]:
    ctx = row.ctx
    field = row.field("rc")
    items = ctx.array(ctx.get(row.table, "rc", "plant"), field)
    if len(items) > MAX_BRANCHES:
        ctx.fail(field, f"at most {MAX_BRANCHES} RC branches, got {len(items)}")
    out = []
    for k, item in enumerate(items):
        path = f"{field}[{k}]"
        tbl = ctx.table(item, path)
        ctx.check_keys(tbl, path, ("r", "c"))
        r = _table(row, ctx.get(tbl, "r", path), f"{path}.r", "r", 0.0, strict=False)
        c = _table(row, ctx.get(tbl, "c", path), f"{path}.c", "c", 0.0, strict=True)
        out.append(RcBranch(r, c))
    return tuple(out)


def parse(row: PlantRow) -> TheveninParams:
    """One BESS's parameters from its merged table (see the module docstring)."""
    ctx, tbl = row.ctx, row.table
    set_name = str(tbl.get("parameter_set", ""))
    temperature = _number(row, "temperature_c", -60.0, 100.0, strict=False)
    set_temperature = SETS.get(set_name, {}).get("temperature_c")
    if set_temperature is not None and temperature != set_temperature:
        from_set = [
            k for k in ("ocv", "r0", "rc") if row.field(k).startswith("plant.parameter_set")
        ]
        if from_set:
            ctx.fail(
                row.field("temperature_c"),
                f"the {set_name} tables hold {set_temperature:g} degC; at temperature_c = "
                f"{temperature:g} give {', '.join(from_set)} for that temperature",
            )
    n_s = _count(row, "n_series", 1, MAX_CELLS)
    n_p = _count(row, "n_parallel", 1, MAX_CELLS)
    if "v_nom" in tbl:
        v_nom = _number(row, "v_nom", 0.0)
    else:
        v_nom = n_s * _number(row, "v_cell_nom", 0.0)
    v_min = _number(row, "v_min", 0.0)
    v_max = _number(row, "v_max", 0.0)
    if v_min >= v_max:
        ctx.fail(row.field("v_min"), f"v_min = {v_min:g} V must be below v_max = {v_max:g} V")
    params = TheveninParams(
        parameter_set=set_name or "(none)",
        substeps=_count(row, "substeps", DEFAULT_SUBSTEPS, MAX_SUBSTEPS),
        temperature_c=temperature,
        capacity_ah=_number(row, "capacity_ah", 0.0),
        n_series=n_s,
        n_parallel=n_p,
        v_nom=v_nom,
        ocv=_table(row, ctx.get(tbl, "ocv", "plant"), row.field("ocv"), "ocv", 0.0, strict=True),
        r0=_table(row, ctx.get(tbl, "r0", "plant"), row.field("r0"), "r0", 0.0, strict=False),
        rc=_rc(row),
        eta_charge=_number(row, "eta_charge", 0.0, 1.0),
        v_min=v_min,
        v_max=v_max,
        i_max=_number(row, "i_max", 0.0),
        converter=_converter(row),
    )
    if row.capacity_kwh is not None:
        pack_kwh = params.energy_wh / 1000.0
        if abs(pack_kwh - row.capacity_kwh) > 1e-6 * pack_kwh:
            ctx.fail(
                f"nodes[{row.index}].capacity_kwh",
                f"capacity_kwh = {row.capacity_kwh:g} is not the pack's Q x V_nom = "
                f"{params.q_ah:g} Ah x {params.v_nom:g} V = {pack_kwh:g} kWh",
            )
    return params


DECLARATION = PlantModelDecl(
    name="thevenin", keys=KEYS, node_keys=NODE_KEYS, parse=parse, sets=SETS
)
