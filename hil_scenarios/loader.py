"""Load and validate scenario files (TOML): :func:`load_scenario`, :func:`loads_scenario`.

The format is described in ``hil_scenarios/FORMAT.md``. Every problem raises
:class:`dbc.errors.ScenarioError` naming the file, the field and the reason on one line,
e.g. ``case1.toml: nodes[2].soc0: 1.2 is outside [0, 1]``. Field paths use the TOML names; array
entries are numbered from 0 in file order (``nodes[0]`` is the first ``[[nodes]]`` table).
The first problem found is reported. Problems that do not stop a run (a step load, a coarse
integration step) become strings in :attr:`Scenario.warnings`.
"""

from __future__ import annotations

import difflib
import math
import re
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, NoReturn

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - python 3.10
    import tomli as tomllib

from bms_node import graph as g
from dbc import textfile
from dbc.errors import ScenarioError
from hil_scenarios import limits
from hil_scenarios.communication import communication
from hil_scenarios.faults import FAULT_KINDS, ROW_KEYS, check_sensor_faults, parse_faults
from hil_scenarios.loads import evaluate
from hil_scenarios.model import (
    MIN_RHO_INF,
    EstimatorSpec,
    GainSet,
    LoadProfile,
    NodeSpec,
    PrescribedTimeGains,
    Scenario,
    Timing,
)
from hil_scenarios.network import parse_network
from hil_scenarios.plant import parse_plant
from hil_scenarios.security import check_resilience, parse_security
from hil_scenarios.sensors import parse_sensors

__all__ = [
    "load_scenario",
    "loads_scenario",
    "explicit_step_limits",
    "DEFAULT_GAINS",
    "FAULT_KINDS",
    "BITRATES",
]

BITRATES = (125_000, 250_000, 500_000, 1_000_000)
UNITS = ("proportional", "kwh")
ESTIMATOR_KINDS = ("ppc", "linear", "prescribed_time")
GRAPH_KINDS = ("ring", "line", "star", "complete", "random", "edges")
LOAD_KINDS = ("constant", "sine", "steps", "piecewise_linear", "csv")
# FAULT_KINDS: the fault kinds of the one table, hil_scenarios/faults.py (KINDS)

#: Estimator gains used when the scenario leaves them out (checked on Case 1, docs/DESIGN.md section 1).
DEFAULT_GAINS: dict[str, float] = {"k": 3e-3, "k_r": 5.0, "rho_inf": 0.005, "lambda": 2.0}
#: Timing defaults.
DEFAULT_SUBSTEPS = 20
DEFAULT_BITRATE = 500_000
DEFAULT_SILENCE_TICKS = 3
#: Default power rating when a scenario gives none: 1/h in proportional units (a full battery in
#: an hour), and 1 C (rating_kw = capacity_kwh) in kWh units.
DEFAULT_RATING = 1.0

TOP_KEYS = (
    "name",
    "description",
    "a1",
    "a2",
    "units",
    "timing",
    "estimator",
    "graph",
    "defaults",
    "nodes",
    "faults",
    "security",
    "communication",
    "plant",
    "network",
    "sensors",
)
TIMING_KEYS = ("duration_h", "period_s", "substeps", "bitrate", "silence_ticks", "cycle_ms",
               "plant_channel", "plant_bitrate", "watchdog_s")  # fmt: skip
GAIN_KEYS = ("k", "k_r", "rho0", "rho_inf", "lambda")
ESTIMATOR_KEYS = (
    "kind",
    "compare",
    "on_escape",
    *GAIN_KEYS,
    "power",
    "soc",
    "linear",
    "prescribed_time",
)
ON_ESCAPE = ("reopen", "saturate")
PT_KEYS = ("alpha", "beta", "t_p", "h", "mu_max")
PT_INT_KEYS = ("substeps",)
GRAPH_KEYS_BY_KIND: dict[str, tuple[str, ...]] = {
    "ring": (),
    "line": (),
    "complete": (),
    "star": ("center",),
    "random": ("p", "seed"),
    "edges": ("edges",),
}
NODE_KEYS_BY_UNITS: dict[str, tuple[str, ...]] = {
    "proportional": ("rating", "k_e"),
    "kwh": ("capacity_kwh", "rating_kw"),
}
LOAD_KEYS_BY_KIND: dict[str, tuple[str, ...]] = {
    "constant": ("value",),
    "sine": ("offset", "amplitude", "omega", "phase"),
    "steps": ("times", "values"),
    "piecewise_linear": ("points",),
    "csv": ("file",),
}
FAULT_KEYS = ROW_KEYS  # the keys of a [[faults]] row besides its kind's parameters

STEP_WARNING = (
    "breaks Assumption 1 (bounded dD/dt); expect funnel escapes at the steps; "
    "use piecewise_linear ramps"
)

_REQUIRED: Any = object()


def _join(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def _describe(value: Any) -> str:
    if isinstance(value, bool):
        return f"boolean {str(value).lower()}"
    if isinstance(value, int):
        return f"integer {value}"
    if isinstance(value, float):
        return f"float {value:g}"
    if isinstance(value, str):
        return f"string {value!r}"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "an array"
    return f"{type(value).__name__} {value!s}"


def _fmt(x: float) -> str:
    return f"{x:g}"


class _Ctx:
    """Where we are: the file name (for messages) and the directory for relative paths."""

    def __init__(
        self, file: str, base_dir: Path, embedded: Mapping[str, str] | None = None
    ) -> None:
        self.file = file
        self.base_dir = base_dir
        self.warnings: list[str] = []
        self.embedded = embedded  # texts of the files the scenario uses (from a log), or None
        self.files: dict[str, str] = {}  # the files read: name as written -> text
        self.duration_h = 0.0  # the run's horizon, once timing is read
        self.bus = True  # the scenario runs on a CAN bus: its values must fit the DBC

    def fail(self, field: str, reason: str) -> NoReturn:
        reason = " ".join(str(reason).split())  # one line, always
        raise ScenarioError(self.file, field or "(top level)", reason)

    # ---- keys ------------------------------------------------------------------------------

    def check_keys(
        self,
        table: Mapping[str, Any],
        path: str,
        allowed: Iterable[str],
        elsewhere: Mapping[str, str] | None = None,
    ) -> None:
        """Reject keys not in ``allowed``; ``elsewhere``: misplaced known keys -> reason."""
        allowed = tuple(allowed)
        for key in table:
            if key in allowed:
                continue
            if elsewhere and key in elsewhere:
                self.fail(_join(path, key), elsewhere[key])
            self.fail(_join(path, key), _unknown(key, allowed, "key"))

    def unknown(self, value: str, known: Iterable[str], what: str) -> str:
        """The reason for an unknown ``value`` of ``what``, with the nearest known one."""
        return _unknown(value, known, what)

    def choice(self, value: str, choices: Iterable[str], field: str, what: str) -> str:
        choices = tuple(choices)
        if value not in choices:
            self.fail(field, _unknown(value, choices, what))
        return value

    # ---- typed getters ---------------------------------------------------------------------

    def get(self, table: Mapping[str, Any], key: str, path: str, default: Any = _REQUIRED) -> Any:
        if key not in table:
            if default is _REQUIRED:
                self.fail(_join(path, key), "missing required key")
            return default
        return table[key]

    def number(self, value: Any, field: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(field, f"expected a number, got {_describe(value)}")
        if not math.isfinite(value):
            self.fail(field, f"expected a finite number, got {value}")
        return float(value)

    def num(
        self, table: Mapping[str, Any], key: str, path: str, default: Any = _REQUIRED
    ) -> float | Any:
        if key not in table and default is not _REQUIRED:
            return default
        return self.number(self.get(table, key, path), _join(path, key))

    def integer(self, value: Any, field: str) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(field, f"expected an integer, got {_describe(value)}")
        return int(value)

    def int_(self, table: Mapping[str, Any], key: str, path: str, default: Any = _REQUIRED) -> int:
        if key not in table and default is not _REQUIRED:
            return default
        return self.integer(self.get(table, key, path), _join(path, key))

    def string(self, value: Any, field: str) -> str:
        if not isinstance(value, str):
            self.fail(field, f"expected a string, got {_describe(value)}")
        return value

    def str_(self, table: Mapping[str, Any], key: str, path: str, default: Any = _REQUIRED) -> str:
        if key not in table and default is not _REQUIRED:
            return default
        return self.string(self.get(table, key, path), _join(path, key))

    def table(self, value: Any, field: str) -> dict[str, Any]:
        if not isinstance(value, dict):
            self.fail(field, f"expected a table, got {_describe(value)}")
        return value

    def array(self, value: Any, field: str) -> list[Any]:
        if not isinstance(value, list):
            self.fail(field, f"expected an array, got {_describe(value)}")
        return value

    def positive(self, value: float, field: str, name: str | None = None) -> float:
        if not value > 0:
            label = f"{name} = " if name else ""
            self.fail(field, f"{label}{_fmt(value)} must be positive")
        return value


def _unknown(value: str, known: Iterable[str], what: str) -> str:
    known = sorted(known)
    close = difflib.get_close_matches(value, known, n=1, cutoff=0.6)
    if close:
        return f"unknown {what} {value!r}; did you mean {close[0]!r}?"
    if known:
        return f"unknown {what} {value!r}; expected one of: {', '.join(known)}"
    return f"unknown {what} {value!r}; this table takes no keys here"


# ---- public entry points -------------------------------------------------------------------


def load_scenario(path: str | Path) -> Scenario:
    """Read, parse and validate a scenario file. Raises :class:`ScenarioError`."""
    p = Path(path)
    file = textfile.shown(path)  # one line in messages, whatever the name holds
    try:
        text = textfile.read_text(p, "scenario")
    except textfile.InputFileError as exc:
        raise ScenarioError(file, "file", exc.reason) from None
    return loads_scenario(text, source=file, base_dir=p.parent, name=p.stem)


def loads_scenario(
    text: str,
    source: str = "<string>",
    *,
    base_dir: str | Path | None = None,
    name: str | None = None,
    files: Mapping[str, str] | None = None,
    bus: bool = True,
) -> Scenario:
    """Parse and validate scenario ``text``; ``source`` names it in messages.

    ``bus=False`` loads it for the reference runner only (no CAN): the period is then not bound
    to what the DBC's ``Sync.PeriodMs`` carries (the sampled-data stability map sweeps beyond).

    ``base_dir`` resolves relative CSV paths (default: the directory of ``source`` if it is a
    path, else the working directory); ``name`` is the default scenario name (default: the stem
    of ``source``, or ``"scenario"``). ``files`` maps the file names the scenario uses (as
    written in it) to their texts, as a run log embeds them: then no file is read from disk.
    """
    is_path = not (source.startswith("<") and source.endswith(">"))
    if base_dir is None:
        base_dir = Path(source).parent if is_path else Path.cwd()
    if name is None:
        name = Path(source).stem if is_path else "scenario"
    ctx = _Ctx(source, Path(base_dir), files)
    ctx.bus = bus
    data = _parse_toml(ctx, text)
    return _build(ctx, data, text, name)


# ---- parsing -------------------------------------------------------------------------------

_AT_RE = re.compile(r"\s*\(at line (\d+), column (\d+)\)\s*$")
_AT_EOF_RE = re.compile(r"\s*\(at end of document\)\s*$")


def _parse_toml(ctx: _Ctx, text: str) -> dict[str, Any]:
    try:
        return textfile.loads_toml(text)
    except textfile.TomlDepthError as exc:
        ctx.fail(exc.field, exc.reason)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc.msg if hasattr(exc, "msg") else exc)
        full = str(exc)
        m = _AT_RE.search(full)
        line = getattr(exc, "lineno", None)
        col = getattr(exc, "colno", None)
        if m:
            line, col = int(m.group(1)), int(m.group(2))
            msg = _AT_RE.sub("", msg)
        elif _AT_EOF_RE.search(full):
            msg = _AT_EOF_RE.sub("", msg)
            line = text.count("\n") + 1
        if line is None:
            ctx.fail("toml", f"TOML syntax error: {msg}")
        where = f", column {col}" if col else ""
        ctx.fail(f"line {line}", f"TOML syntax error: {msg}{where}")


def _build(ctx: _Ctx, data: dict[str, Any], text: str, default_name: str) -> Scenario:
    ctx.check_keys(data, "", TOP_KEYS)
    name = _name(ctx, data, default_name)
    description = ctx.str_(data, "description", "", "")
    units = ctx.choice(ctx.str_(data, "units", "", "proportional"), UNITS, "units", "units")

    a1 = ctx.num(data, "a1", "", 0.9)
    a2 = ctx.num(data, "a2", "", 0.1)
    for key, val in (("a1", a1), ("a2", a2)):
        if not 0.0 <= val <= 1.0:
            ctx.fail(key, f"{key} = {_fmt(val)} is outside [0, 1]")
    if a2 >= a1:
        ctx.fail("a2", f"a2 = {_fmt(a2)} must be below a1 = {_fmt(a1)}")

    timing = _timing(ctx, ctx.table(ctx.get(data, "timing", ""), "timing"))
    nodes = _nodes(ctx, data, units, a1, a2)
    ids = [n.id for n in nodes]
    capacities = [1.0 / n.k_e if units == "kwh" else None for n in nodes]
    plant = parse_plant(ctx, data, ids, units, capacities)
    network = parse_network(ctx, data, nodes, units, plant)
    edges = _graph(ctx, ctx.table(ctx.get(data, "graph", ""), "graph"), ids)
    estimator = _estimator(ctx, ctx.table(data.get("estimator", {}), "estimator"), nodes, edges)
    faults, fault_specs = parse_faults(ctx, data.get("faults", []), ids, edges, timing)
    security = parse_security(ctx, ctx.table(data.get("security", {}), "security"))
    check_resilience(ctx, security, ids, edges)
    sensors = parse_sensors(ctx, data, plant, security)
    check_sensor_faults(ctx, fault_specs, sensors)
    _stability_warnings(ctx, estimator, timing, ids, edges)
    comm = communication(ctx, data, estimator, timing)
    for k, kind in enumerate(estimator.compare if comm.event else ()):
        problem = event_estimator_problem(kind)
        if problem:
            ctx.fail(f"estimator.compare[{k}]", f"{problem} ([communication] est = 'event')")
    ticks = timing.duration_h / timing.period_h
    if abs(ticks - round(ticks)) > 1e-6 * max(1.0, ticks):
        ctx.warnings.append(
            f"timing: duration_h is not a whole number of periods ({ticks:.4g} ticks); "
            f"the run is rounded to {timing.n_ticks} ticks"
        )
    warning = limits.wall_time_warning(timing.n_ticks, len(nodes))
    if warning:
        ctx.warnings.append(warning)
    scenario = Scenario(
        name=name,
        description=description,
        source=ctx.file,
        text=text,
        nodes=tuple(nodes),
        edges=tuple(edges),
        estimator=estimator,
        timing=timing,
        a1=a1,
        a2=a2,
        faults=faults,
        fault_specs=fault_specs,
        files=tuple(ctx.files.items()),
        warnings=tuple(ctx.warnings),
        security=security,
        communication=comm,
        plant=plant,
        network=network,
        sensors=sensors,
    )
    return scenario


#: What a scenario name may hold: it names the default log ``runs/<name>.mcap``, so it must
#: stay a plain file name (no directory part, no leading dot).
_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.+=-]{0,99}")


def _name(ctx: _Ctx, data: dict[str, Any], default: str) -> str:
    """The scenario's ``name``: a given one must be a plain file name (else an error); the
    default (the file's stem) is made one (characters outside the set become ``_``)."""
    if "name" not in data:
        safe = re.sub(r"[^A-Za-z0-9_.+=-]", "_", default).lstrip(".")[:100]
        return safe or "scenario"
    name = ctx.str_(data, "name", "")
    if not _NAME_RE.fullmatch(name):
        ctx.fail(
            "name",
            f"{name!r} is not a plain file name (it names the default log runs/<name>.mcap): "
            "use letters, digits and _ . + = - (at most 100, no leading dot or slash)",
        )
    return name


def _timing(ctx: _Ctx, t: dict[str, Any]) -> Timing:
    p = "timing"
    ctx.check_keys(t, p, TIMING_KEYS)
    duration_h = ctx.positive(ctx.num(t, "duration_h", p), "timing.duration_h", "duration_h")
    period_s = ctx.num(t, "period_s", p)
    if not period_s > 0:
        ctx.fail("timing.period_s", f"period_s = {_fmt(period_s)} must be positive")
    lo_s, hi_s = limits.period_range_s()
    if ctx.bus and not lo_s <= period_s <= hi_s:
        ctx.fail(
            "timing.period_s",
            f"period_s = {_fmt(period_s)} s is outside the {_fmt(lo_s)} .. {_fmt(hi_s)} s "
            "the DBC's Sync.PeriodMs carries",
        )
    units = limits.period_units(period_s)
    if ctx.bus and abs(units - round(units)) > 1e-9 * units:
        ctx.warnings.append(
            f"timing: period_s = {_fmt(period_s)} s is not a whole number of the DBC's "
            f"Sync.PeriodMs units; the nodes integrate over {_fmt(round(units) / 1e3)} s"
        )
    if period_s > duration_h * 3600.0:
        ctx.fail(
            "timing.period_s",
            f"period_s = {_fmt(period_s)} s is longer than the run "
            f"(duration_h = {_fmt(duration_h)} h = {_fmt(duration_h * 3600.0)} s)",
        )
    ticks = duration_h * 3600.0 / period_s
    if not ticks <= limits.MAX_TICKS:
        ctx.fail(
            "timing.duration_h",
            f"duration_h = {_fmt(duration_h)} h is {ticks:.3g} ticks of {_fmt(period_s)} s; "
            f"the DBC's Sync.Tick counts {limits.MAX_TICKS:,} ticks",
        )
    ctx.duration_h = duration_h
    substeps = ctx.int_(t, "substeps", p, DEFAULT_SUBSTEPS)
    if not 1 <= substeps <= limits.MAX_SUBSTEPS:
        ctx.fail(
            "timing.substeps",
            f"substeps = {substeps} must be at least 1 and at most {limits.MAX_SUBSTEPS:,}",
        )
    bitrate = ctx.int_(t, "bitrate", p, DEFAULT_BITRATE)
    if bitrate not in BITRATES:
        ctx.fail(
            "timing.bitrate",
            f"bitrate {bitrate} is not one of {', '.join(str(b) for b in BITRATES)} bit/s",
        )
    silence = ctx.int_(t, "silence_ticks", p, DEFAULT_SILENCE_TICKS)
    if not 1 <= silence <= limits.MAX_TICKS:
        ctx.fail(
            "timing.silence_ticks",
            f"silence_ticks = {silence} must be at least 1 and at most {limits.MAX_TICKS:,}",
        )
    cycle_ms = None
    if "cycle_ms" in t:
        cycle_ms = ctx.num(t, "cycle_ms", p)
        if not 0 < cycle_ms <= period_s * 1000.0:
            ctx.fail(
                "timing.cycle_ms",
                f"cycle_ms = {_fmt(cycle_ms)} must be positive and at most the period "
                f"({_fmt(period_s * 1000.0)} ms)",
            )
    plant = t.get("plant_channel", False)
    if not isinstance(plant, bool):
        ctx.fail("timing.plant_channel", f"expected true or false, got {_describe(plant)}")
    plant_bitrate = None
    if "plant_bitrate" in t:
        plant_bitrate = ctx.int_(t, "plant_bitrate", p)
        if plant_bitrate not in BITRATES or not plant:
            ctx.fail(
                "timing.plant_bitrate",
                f"plant_bitrate {plant_bitrate} needs plant_channel = true and one of "
                f"{', '.join(str(b) for b in BITRATES)} bit/s",
            )
    watchdog_s = None
    if "watchdog_s" in t:
        watchdog_s = ctx.num(t, "watchdog_s", p)
        if not period_s <= watchdog_s <= duration_h * 3600.0:
            ctx.fail(
                "timing.watchdog_s",
                f"watchdog_s = {_fmt(watchdog_s)} must be at least the period "
                f"({_fmt(period_s)} s) and at most the run ({_fmt(duration_h * 3600.0)} s)",
            )
    return Timing(
        plant_bitrate=plant_bitrate,
        duration_h=duration_h,
        period_s=period_s,
        substeps=substeps,
        bitrate=bitrate,
        silence_ticks=silence,
        cycle_ms=cycle_ms,
        plant_channel=plant,
        watchdog_s=watchdog_s,
    )


# ---- nodes and loads -----------------------------------------------------------------------


def _misplaced_node_keys(units: str) -> dict[str, str]:
    if units == "kwh":
        return {
            "rating": "with units = 'kwh' give the rating in kW as rating_kw",
            "k_e": "with units = 'kwh' K_E is 1/capacity_kwh; give capacity_kwh",
        }
    return {
        "capacity_kwh": "capacity_kwh needs units = 'kwh' (this scenario is proportional)",
        "rating_kw": "rating_kw needs units = 'kwh'; in proportional units give rating (1/h)",
    }


def _nodes(ctx: _Ctx, data: dict[str, Any], units: str, a1: float, a2: float) -> list[NodeSpec]:
    unit_keys = NODE_KEYS_BY_UNITS[units]
    misplaced = _misplaced_node_keys(units)
    defaults = ctx.table(data.get("defaults", {}), "defaults")
    ctx.check_keys(defaults, "defaults", ("load", *unit_keys), misplaced)

    raw_nodes = ctx.array(ctx.get(data, "nodes", ""), "nodes")
    if len(raw_nodes) < 2:
        ctx.fail("nodes", f"a scenario needs at least 2 nodes, got {len(raw_nodes)}")
    seen: dict[int, int] = {}
    nodes: list[NodeSpec] = []
    for i, raw in enumerate(raw_nodes):
        path = f"nodes[{i}]"
        tbl = ctx.table(raw, path)
        ctx.check_keys(tbl, path, ("id", "soc0", "load", "plant", *unit_keys), misplaced)

        def pick(key: str, tbl: dict[str, Any] = tbl, path: str = path) -> tuple[Any, str]:
            """The node's own value, else the [defaults] one, with the field it came from."""
            if key in tbl:
                return tbl[key], _join(path, key)
            if key in defaults:
                return defaults[key], _join("defaults", key)
            return _REQUIRED, _join(path, key)

        node_id = ctx.int_(tbl, "id", path)
        if not 1 <= node_id <= 127:
            ctx.fail(f"{path}.id", f"node id {node_id} is outside the CANopen range 1..127")
        if node_id in seen:
            ctx.fail(f"{path}.id", f"duplicate node id {node_id} (also nodes[{seen[node_id]}])")
        seen[node_id] = i

        soc0 = ctx.num(tbl, "soc0", path)
        if not 0.0 <= soc0 <= 1.0:
            ctx.fail(f"{path}.soc0", f"soc0 = {_fmt(soc0)} is outside [0, 1]")
        if not a2 < soc0 < a1:
            ctx.fail(
                f"{path}.soc0",
                f"soc0 = {_fmt(soc0)} is not strictly between a2 = {_fmt(a2)} and a1 = {_fmt(a1)}",
            )

        if units == "kwh":
            cap, cap_field = pick("capacity_kwh")
            if cap is _REQUIRED:
                ctx.fail(
                    cap_field,
                    "missing required key with units = 'kwh' (give it here or in [defaults])",
                )
            cap = ctx.positive(ctx.number(cap, cap_field), cap_field, "capacity_kwh")
            k_e = 1.0 / cap
            rating_kw, r_field = pick("rating_kw")
            rating_kw_given = rating_kw is not _REQUIRED
            if rating_kw is _REQUIRED:
                rating_kw = cap * DEFAULT_RATING  # 1 C
            else:
                rating_kw = ctx.positive(ctx.number(rating_kw, r_field), r_field, "rating_kw")
            rating = rating_kw * k_e
            scale = k_e
            _check_rating(ctx, rating, r_field if rating_kw_given else cap_field)
        else:
            k_e_raw, k_field = pick("k_e")
            k_e = (
                1.0
                if k_e_raw is _REQUIRED
                else ctx.positive(ctx.number(k_e_raw, k_field), k_field, "k_e")
            )
            rating_raw, r_field = pick("rating")
            rating = (
                DEFAULT_RATING
                if rating_raw is _REQUIRED
                else ctx.positive(ctx.number(rating_raw, r_field), r_field, "rating")
            )
            scale = 1.0
            _check_rating(ctx, rating, r_field)

        load_raw, load_field = pick("load")
        if load_raw is _REQUIRED:
            ctx.fail(load_field, "missing required key (give it here or in [defaults])")
        load = _load(ctx, load_raw, load_field, scale)
        _check_load(ctx, load, load_field, scale)
        if not load.continuous:
            ctx.warnings.append(f"{load_field}: a steps profile {STEP_WARNING}")
        nodes.append(NodeSpec(id=node_id, soc0=soc0, k_e=k_e, rating=rating, load=load))
    return nodes


def _check_rating(ctx: _Ctx, rating: float, field: str) -> None:
    """A set-point up to the rating must fit the DBC's Cmd.PowerSetpoint."""
    lo, hi = limits.power_range("Cmd", "PowerSetpoint")
    top = min(-lo, hi)
    if rating > top:
        ctx.fail(
            field,
            f"the rating {_fmt(rating)} /h is above the {_fmt(top)} /h the DBC's "
            f"Cmd.PowerSetpoint carries",
        )


#: |omega| x duration_h at most: beyond it sin() of a float has lost all precision.
MAX_PHASE_RAD = 1e12


def _check_load(ctx: _Ctx, load: LoadProfile, path: str, scale: float) -> None:
    """Every value the profile takes must fit the DBC's Meas.Load (proportional, 1/h)."""
    if load.kind == "constant":
        values = [load.value]
    elif load.kind == "sine":
        if abs(load.omega) * ctx.duration_h > MAX_PHASE_RAD:
            ctx.fail(
                f"{path}.omega",
                f"omega = {_fmt(load.omega)} rad/h turns {_fmt(abs(load.omega) * ctx.duration_h)} "
                f"rad over the run; at most {_fmt(MAX_PHASE_RAD)}",
            )
        values = [load.offset - abs(load.amplitude), load.offset + abs(load.amplitude)]
    elif load.kind == "steps":
        values = list(load.values)
    else:
        values = [v for _, v in load.points]
    lo, hi = limits.power_range("Meas", "Load")
    low, high = min(values), max(values)
    if low < lo or high > hi:
        bad = low if low < lo else high
        unit = "/h" if scale == 1.0 else f"/h ({_fmt(bad / scale)} kW)"
        ctx.fail(
            path,
            f"the load reaches {_fmt(bad)} {unit}; the DBC's Meas.Load carries "
            f"{_fmt(lo)} .. {_fmt(hi)} /h",
        )


def _increasing(ctx: _Ctx, times: list[float], path: str, label: str) -> None:
    for k in range(1, len(times)):
        if not times[k] > times[k - 1]:
            ctx.fail(
                f"{path}[{k}]",
                f"{label} must increase: {_fmt(times[k])} is not after {_fmt(times[k - 1])}",
            )


def _load(ctx: _Ctx, raw: Any, path: str, scale: float) -> LoadProfile:
    """A load profile; ``scale`` (K_E in kWh units, else 1) turns kW values into 1/h."""
    if isinstance(raw, (int, float)) and not isinstance(raw, bool):
        return LoadProfile(kind="constant", value=ctx.number(raw, path) * scale)
    if not isinstance(raw, dict):
        ctx.fail(path, f"expected a table or a number, got {_describe(raw)}")
    kind = ctx.choice(ctx.str_(raw, "kind", path), LOAD_KINDS, f"{path}.kind", "load kind")
    other = {
        key: f"{key!r} is not used by load kind {kind!r} (only by {k!r})"
        for k, keys in LOAD_KEYS_BY_KIND.items()
        for key in keys
        if key not in LOAD_KEYS_BY_KIND[kind]
    }
    ctx.check_keys(raw, path, ("kind", *LOAD_KEYS_BY_KIND[kind]), other)

    if kind == "constant":
        return LoadProfile(kind="constant", value=ctx.num(raw, "value", path) * scale)
    if kind == "sine":
        return LoadProfile(
            kind="sine",
            offset=ctx.num(raw, "offset", path) * scale,
            amplitude=ctx.num(raw, "amplitude", path) * scale,
            omega=ctx.num(raw, "omega", path, 1.0),
            phase=ctx.num(raw, "phase", path, 0.0),
        )
    if kind == "steps":
        times_raw = ctx.array(ctx.get(raw, "times", path), f"{path}.times")
        values_raw = ctx.array(ctx.get(raw, "values", path), f"{path}.values")
        times = [ctx.number(v, f"{path}.times[{k}]") for k, v in enumerate(times_raw)]
        values = [ctx.number(v, f"{path}.values[{k}]") * scale for k, v in enumerate(values_raw)]
        if not times:
            ctx.fail(f"{path}.times", "needs at least one entry")
        if len(values) != len(times):
            ctx.fail(
                f"{path}.values",
                f"{len(values)} value(s) for {len(times)} time(s); times and values must pair up",
            )
        _increasing(ctx, times, f"{path}.times", "times")
        return LoadProfile(kind="steps", times=tuple(times), values=tuple(values))
    if kind == "piecewise_linear":
        pts_raw = ctx.array(ctx.get(raw, "points", path), f"{path}.points")
        if not pts_raw:
            ctx.fail(f"{path}.points", "needs at least one [t_h, value] point")
        points = []
        for k, pt in enumerate(pts_raw):
            f = f"{path}.points[{k}]"
            if not isinstance(pt, list) or len(pt) != 2:
                ctx.fail(f, f"expected a [t_h, value] pair, got {_describe(pt)}")
            points.append((ctx.number(pt[0], f), ctx.number(pt[1], f) * scale))
        _increasing(ctx, [t for t, _ in points], f"{path}.points", "point times")
        return LoadProfile(kind="piecewise_linear", points=tuple(points))
    # csv
    file = ctx.str_(raw, "file", path)
    points = _read_csv(ctx, file, f"{path}.file", scale)
    return LoadProfile(kind="csv", points=tuple(points), source=file)


def _read_csv(ctx: _Ctx, file: str, field: str, scale: float) -> list[tuple[float, float]]:
    """Rows ``time_h,value``; an optional header line first; blank lines and ``#`` comments."""
    if ctx.embedded is not None:
        if file not in ctx.embedded:
            ctx.fail(field, f"CSV file {file!r} is not embedded in the log")
        text = ctx.embedded[file]
    else:
        p = Path(file)
        if not p.is_absolute():
            p = ctx.base_dir / p
        try:
            text = textfile.read_text(p, "load CSV")
        except textfile.InputFileError as exc:
            if exc.reason == "no such file":
                ctx.fail(field, f"CSV file {file!r} not found (looked for {exc.path})")
            ctx.fail(field, f"CSV file {file!r}: {exc.reason}")
    ctx.files[file] = text
    points: list[tuple[float, float]] = []
    first_content = True
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        cells = [c.strip() for c in s.split(",")]
        try:
            if len(cells) != 2:
                raise ValueError
            t, v = float(cells[0]), float(cells[1])
            if not (math.isfinite(t) and math.isfinite(v)):
                raise ValueError
        except ValueError:
            if first_content and not points:
                first_content = False
                continue  # header line
            ctx.fail(
                field, f"{file} row {lineno}: expected 'time_h,value' (two numbers), got {s!r}"
            )
        first_content = False
        if points and not t > points[-1][0]:
            ctx.fail(
                field,
                f"{file} row {lineno}: time {_fmt(t)} is not after the previous row's "
                f"{_fmt(points[-1][0])}",
            )
        points.append((t, v * scale))
    if not points:
        ctx.fail(field, f"{file} has no data rows")
    return points


# ---- graph ---------------------------------------------------------------------------------


def _graph(ctx: _Ctx, tbl: dict[str, Any], ids: list[int]) -> list[tuple[int, int]]:
    p = "graph"
    kind = ctx.choice(ctx.str_(tbl, "kind", p), GRAPH_KINDS, "graph.kind", "graph kind")
    other = {
        key: f"{key!r} is not used by graph kind {kind!r} (only by {k!r})"
        for k, keys in GRAPH_KEYS_BY_KIND.items()
        for key in keys
        if key not in GRAPH_KEYS_BY_KIND[kind]
    }
    ctx.check_keys(tbl, p, ("kind", *GRAPH_KEYS_BY_KIND[kind]), other)
    known = set(ids)
    id_list = ", ".join(str(i) for i in ids)

    if kind == "ring":
        return g.ring(ids)
    if kind == "line":
        return g.line(ids)
    if kind == "complete":
        return g.complete(ids)
    if kind == "star":
        center = ctx.int_(tbl, "center", p, ids[0])
        if center not in known:
            ctx.fail("graph.center", f"node {center} is not one of the nodes ({id_list})")
        return g.star(ids, center)
    if kind == "random":
        if "seed" not in tbl:
            ctx.fail("graph.seed", "missing required key: a random graph needs a seed")
        seed = ctx.int_(tbl, "seed", p)
        if seed < 0:
            ctx.fail("graph.seed", f"seed = {seed} must be non-negative")
        prob = ctx.num(tbl, "p", p, 0.3)
        if not 0.0 <= prob <= 1.0:
            ctx.fail("graph.p", f"p = {_fmt(prob)} is outside [0, 1]")
        return g.random_connected(ids, prob, seed)

    # explicit edges
    raw = ctx.array(ctx.get(tbl, "edges", p), "graph.edges")
    if not raw:
        ctx.fail("graph.edges", "needs at least one edge")
    edges: dict[tuple[int, int], int] = {}
    for k, e in enumerate(raw):
        f = f"graph.edges[{k}]"
        if not isinstance(e, list) or len(e) != 2:
            ctx.fail(f, f"expected a [node, node] pair, got {_describe(e)}")
        a, b = ctx.integer(e[0], f), ctx.integer(e[1], f)
        for n in (a, b):
            if n not in known:
                ctx.fail(f, f"node {n} is not one of the nodes ({id_list})")
        if a == b:
            ctx.fail(f, f"self-loop on node {a}")
        key = (min(a, b), max(a, b))
        if key in edges:
            ctx.fail(f, f"duplicate edge {a}-{b} (also graph.edges[{edges[key]}])")
        edges[key] = k
    result = sorted(edges)
    if not g.is_connected(ids, result):
        reach = g.reachable(ids, result, ids[0])
        cut = [i for i in ids if i not in reach]
        ctx.fail(
            "graph.edges",
            f"the graph is disconnected: node(s) {', '.join(str(i) for i in cut)} "
            f"cannot be reached from node {ids[0]}",
        )
    return result


# ---- estimator -----------------------------------------------------------------------------


def _initial_disagreement(
    values: dict[int, float], edges: list[tuple[int, int]]
) -> tuple[float, tuple[int, int] | None]:
    """max over edges |x_i(0) - x_j(0)| and the edge where it occurs."""
    best, where = 0.0, None
    for a, b in edges:
        d = abs(values[a] - values[b])
        if d > best:
            best, where = d, (a, b)
    return best, where


def _auto_rho0(dis: float, rho_inf: float) -> float:
    """2 x the initial disagreement + rho_inf; 2 x rho_inf when there is no disagreement."""
    return 2.0 * dis + rho_inf if dis > 0 else 2.0 * rho_inf


_WHY_RHO = " (the span of the DBC's Est signals: a wider funnel bounds nothing)"
_WHY_MAX = {
    "k": " (1/h)",
    "k_r": " (1/h)",
    "lambda": " (1/h)",
    "rho_inf": _WHY_RHO,
}


def _gains(
    ctx: _Ctx,
    est: dict[str, Any],
    channel: str,
    disagreement: tuple[float, tuple[int, int] | None],
    what: str,
) -> GainSet:
    p = f"estimator.{channel}"
    dis, edge = disagreement
    over = ctx.table(est.get(channel, {}), p)
    ctx.check_keys(over, p, GAIN_KEYS)

    def resolve(key: str) -> tuple[Any, str]:
        if key in over:
            return over[key], f"{p}.{key}"
        if key in est:
            return est[key], f"estimator.{key}"
        return DEFAULT_GAINS.get(key, "auto"), f"estimator.{key}"

    vals: dict[str, float] = {}
    fields: dict[str, str] = {}
    for key in ("k", "k_r", "lambda", "rho_inf"):
        raw, field = resolve(key)
        vals[key] = ctx.positive(ctx.number(raw, field), field, key)
        fields[key] = field
        top = limits.funnel_max() if key == "rho_inf" else limits.MAX_GAIN
        if vals[key] > top:
            ctx.fail(field, f"{key} = {_fmt(vals[key])} is above {_fmt(top)}{_WHY_MAX[key]}")
    if vals["rho_inf"] < MIN_RHO_INF:
        ctx.fail(
            fields["rho_inf"],
            f"rho_inf = {_fmt(vals['rho_inf'])} is below the minimum {_fmt(MIN_RHO_INF)}: "
            f"the DBC resolution 1e-5 of estimate and power signals must be 100x finer "
            f"than rho_inf",
        )
    if not vals["k_r"] > vals["lambda"]:
        ctx.fail(
            fields["k_r"],
            f"k_r = {_fmt(vals['k_r'])} must exceed lambda = {_fmt(vals['lambda'])} "
            f"(the paper needs k_r > lambda)",
        )
    raw, field = resolve("rho0")
    if isinstance(raw, str):
        if raw != "auto":
            ctx.fail(field, f"expected a number or 'auto', got {_describe(raw)}")
        rho0 = _auto_rho0(dis, vals["rho_inf"])
    else:
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            ctx.fail(field, f"expected a number or 'auto', got {_describe(raw)}")
        rho0 = ctx.positive(ctx.number(raw, field), field, "rho0")
        if rho0 > limits.funnel_max():
            ctx.fail(field, f"rho0 = {_fmt(rho0)} is above {_fmt(limits.funnel_max())}{_WHY_RHO}")
        if not rho0 > dis:
            at = f", on edge {edge[0]}-{edge[1]}" if edge else ""
            ctx.fail(
                field,
                f"rho0 = {_fmt(rho0)} is not above the initial disagreement {_fmt(dis)} "
                f"of the {channel} channel ({what}{at})",
            )
        if not rho0 > vals["rho_inf"]:
            ctx.fail(field, f"rho0 = {_fmt(rho0)} must be above rho_inf = {_fmt(vals['rho_inf'])}")
    return GainSet(
        k=vals["k"], k_r=vals["k_r"], rho0=rho0, rho_inf=vals["rho_inf"], lam=vals["lambda"]
    )


def _estimator(
    ctx: _Ctx, est: dict[str, Any], nodes: list[NodeSpec], edges: list[tuple[int, int]]
) -> EstimatorSpec:
    p = "estimator"
    ctx.check_keys(est, p, ESTIMATOR_KEYS)
    kind = ctx.choice(
        ctx.str_(est, "kind", p, "ppc"), ESTIMATOR_KINDS, f"{p}.kind", "estimator kind"
    )
    compare: list[str] = []
    for k, c in enumerate(ctx.array(est.get("compare", []), f"{p}.compare")):
        f = f"{p}.compare[{k}]"
        c = ctx.choice(ctx.string(c, f), ESTIMATOR_KINDS, f, "estimator kind")
        if c == kind:
            ctx.fail(f, f"{c!r} is the main estimator kind already")
        if c in compare:
            ctx.fail(f, f"{c!r} is listed twice")
        compare.append(c)

    d0 = {n.id: float(evaluate(n.load, 0.0)) for n in nodes}
    e0 = {n.id: n.soc0 for n in nodes}
    power = _gains(
        ctx, est, "power", _initial_disagreement(d0, edges), "max over edges |D_i(0) - D_j(0)|"
    )
    soc = _gains(
        ctx, est, "soc", _initial_disagreement(e0, edges), "max over edges |E_i(0) - E_j(0)|"
    )

    lin = ctx.table(est.get("linear", {}), f"{p}.linear")
    ctx.check_keys(lin, f"{p}.linear", ("k",))
    linear_k = ctx.positive(ctx.num(lin, "k", f"{p}.linear", 1.0), f"{p}.linear.k", "k")
    if linear_k > limits.MAX_GAIN:
        ctx.fail(f"{p}.linear.k", f"k = {_fmt(linear_k)} is above {_fmt(limits.MAX_GAIN)} (1/h)")

    pt_path = f"{p}.prescribed_time"
    pt_tbl = ctx.table(est.get("prescribed_time", {}), pt_path)
    ctx.check_keys(pt_tbl, pt_path, PT_KEYS + PT_INT_KEYS)
    base = PrescribedTimeGains()
    pt_vals = {key: ctx.num(pt_tbl, key, pt_path, getattr(base, key)) for key in PT_KEYS}
    pt_substeps = ctx.int_(pt_tbl, "substeps", pt_path, base.substeps)
    if not 0 <= pt_substeps <= limits.MAX_SUBSTEPS:
        ctx.fail(
            f"{pt_path}.substeps",
            f"substeps must be 0 (the timing's) or at least 1 and at most {limits.MAX_SUBSTEPS:,}",
        )
    for key in ("alpha", "t_p", "h", "mu_max"):
        ctx.positive(pt_vals[key], f"{pt_path}.{key}", key)
    if pt_vals["beta"] < 0:
        ctx.fail(f"{pt_path}.beta", f"beta = {_fmt(pt_vals['beta'])} must not be negative")
    for key in ("alpha", "beta", "mu_max", "h"):
        top = limits.MAX_EXPONENT if key == "h" else limits.MAX_GAIN
        if pt_vals[key] > top:
            ctx.fail(f"{pt_path}.{key}", f"{key} = {_fmt(pt_vals[key])} is above {_fmt(top)}")
    if pt_vals["mu_max"] < 1:
        ctx.fail(
            f"{pt_path}.mu_max",
            f"mu_max = {_fmt(pt_vals['mu_max'])} must be at least 1 (mu(0) = 1)",
        )
    on_escape = est.get("on_escape", "reopen")
    if on_escape not in ON_ESCAPE:
        ctx.fail(
            f"{p}.on_escape",
            f"{on_escape!r} is not one of {', '.join(repr(x) for x in ON_ESCAPE)}",
        )
    return EstimatorSpec(
        on_escape=on_escape,
        kind=kind,  # type: ignore[arg-type]
        power=power,
        soc=soc,
        linear_k=linear_k,
        prescribed_time=PrescribedTimeGains(**pt_vals, substeps=pt_substeps),
        compare=tuple(compare),  # type: ignore[arg-type]
    )


def explicit_step_limits(
    est: EstimatorSpec, ids: list[int], edges: list[tuple[int, int]]
) -> list[tuple[str, str, float]]:
    """(estimator kind, channel, limit h): the explicit-integration stability estimate.

    Near consensus the Jacobian is about -(k / rho_inf^2) L - k_r I (PPC) or -k L - k_r I
    (linear), so an explicit step is stable only for dt < 2 / (k lambda_max(L) / rho_inf^2 + k_r)
    (docs/DESIGN.md section 1). One entry per channel and estimator kind the scenario runs.
    """
    kinds = (est.kind, *est.compare)
    lmax = g.lambda_max(ids, edges)
    out = []
    for channel, gs in (("power", est.power), ("soc", est.soc)):
        if "ppc" in kinds:
            out.append(("ppc", channel, 2.0 / (gs.k * lmax / gs.rho_inf**2 + gs.k_r)))
        if "linear" in kinds:
            out.append(("linear", channel, 2.0 / (est.linear_k * lmax + gs.k_r)))
    return out


def _stability_warnings(
    ctx: _Ctx,
    est: EstimatorSpec,
    timing: Timing,
    ids: list[int],
    edges: list[tuple[int, int]],
) -> None:
    """Warn when the estimator sub-step exceeds the explicit-integration estimate of docs/DESIGN.md section 1."""
    dt_h = timing.period_h / timing.substeps
    for kind, channel, limit in explicit_step_limits(est, ids, edges):
        if dt_h >= limit:
            ctx.warnings.append(
                f"timing: the {kind} estimator sub-step period_s / substeps = "
                f"{dt_h * 3600:.3g} s exceeds the stability estimate {limit * 3600:.3g} s "
                f"of the {channel} channel; expect funnel violations"
            )


# ---- the estimator under event-triggered Est (hil_scenarios/communication.py) ---------------


def event_estimator_problem(kind: str) -> str | None:
    """Why estimator ``kind`` cannot run with ``[communication] est = "event"`` (None: it
    can): the trigger threshold is a share of the funnel margin, so only ppc has one. The
    rule communication.py applies to ``[estimator] kind``, here for the comparators and the
    command line's ``--estimator`` (:func:`check_estimator_override`)."""
    if kind == "ppc":
        return None
    return (
        f"event-triggered Est needs the ppc estimator (its funnel sets the threshold), not {kind!r}"
    )


def check_estimator_override(
    scenario: Scenario, kind: str | None, option: str = "--estimator"
) -> None:
    """``--estimator KIND`` of run, node and simulate against the scenario's communication:
    one-line :class:`dbc.errors.BessHilError` naming the option when the loader would
    have refused KIND as the scenario's ``[estimator] kind``."""
    from dbc.errors import BessHilError

    comm = getattr(scenario, "communication", None)
    if kind is None or comm is None or not comm.event:
        return
    problem = event_estimator_problem(kind)
    if problem:
        raise BessHilError(
            f"{option} {kind}: {scenario.source} has [communication] est = 'event': {problem}"
        )
