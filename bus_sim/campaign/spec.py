"""Load and validate a campaign file (TOML): :func:`load_spec`.

The format is in docs/campaigns.md. Every problem raises
:class:`dbc.errors.ScenarioError` naming the campaign file, the field and the reason on
one line, as the scenario loader does (``loss.toml: grid."faults.loss.rate"[2]: expected a
number, got string 'x'``). Each point's scenario is then validated by the scenario loader
itself (:func:`bus_sim.campaign.points.build_points`).
"""

from __future__ import annotations

import difflib
import hashlib
import math
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - python 3.10
    import tomli as tomllib

from bus_sim.campaign.columns import DEFAULT_METRICS, METRICS
from dbc import textfile
from dbc.errors import ScenarioError
from hil_scenarios.faults import ROW_KEYS, kind_names, params_of

MODES = ("reference", "bus")
TOP_KEYS = (
    "name",
    "description",
    "scenario",
    "mode",
    "seed",
    "replicates",
    "metrics",
    "set",
    "faults",
    "grid",
    "sample",
)
#: Roots of a scenario field path a campaign may set or vary.
SCENARIO_ROOTS = ("a1", "a2", "timing", "estimator", "graph", "nodes", "defaults", "plant")
#: Why a reference campaign takes no physical plant (bus_sim/reference/runner.py).
REFERENCE_PLANT = "the reference runner runs the ideal plant only"
#: Keys of a fault row besides its kind and its kind's parameters.
FAULT_ROW_KEYS = tuple(k for k in ROW_KEYS if k != "kind")
#: The most points a campaign may have (grid x samples x replicates): every point is built and
#: validated before any runs (about 5 ms and 2 KB each), so 100,000 points are some 10 minutes
#: of validation and 200 MB; a larger campaign is refused up front, before building any point.
MAX_POINTS = 100_000
#: The bounds of an ``integers`` sample (numpy's int64).
INT64 = (-(2**63), 2**63 - 1)
#: Timing fields only the bus has (the reference runner has no wire).
BUS_ONLY_TIMING = ("bitrate", "cycle_ms", "plant_channel")
#: Fault kinds the reference runner models (bus_sim/reference/runner.py).
REFERENCE_FAULTS = ("node_loss",)
DISTRIBUTIONS = {"uniform": 2, "log_uniform": 2, "integers": 2, "choice": None}
RANGES = ("linspace", "geomspace")


def fault_params(kind: str) -> tuple[str, ...]:
    """The parameters a fault kind takes (attacks included), from the scenario's one fault
    table, the one the loader checks them with (hil_scenarios/faults.py, ``KINDS``); () for an
    unknown kind."""
    return params_of(kind)


@dataclass(frozen=True)
class Sampled:
    """A field drawn at random: ``dist`` of ``args`` (see DISTRIBUTIONS)."""

    path: str
    dist: str
    args: tuple


@dataclass(frozen=True)
class CampaignSpec:
    name: str
    description: str
    source: str  # the campaign file, for messages
    text: str
    scenario_path: Path
    base_text: str  # the base scenario's text
    base_files: tuple[tuple[str, str], ...]  # files it reads (load CSVs), embedded in tasks
    mode: str
    seed: int
    replicates: int
    metrics: tuple[str, ...]
    fixed: dict[str, Any]  # [set]: path -> value, every point
    faults: dict[str, dict[str, Any]]  # [faults.NAME]: rows added to every point
    grid: tuple[tuple[str, tuple], ...]  # (path, values) in file order
    samples: int  # [sample] count
    sampled: tuple[Sampled, ...]
    digest: str  # of the campaign text and the base scenario's texts

    @property
    def params(self) -> list[str]:
        """The varied field paths, grid first, in file order: the table's parameter columns."""
        return [p for p, _ in self.grid] + [s.path for s in self.sampled]

    @property
    def n_points(self) -> int:
        n = math.prod(len(v) for _, v in self.grid) if self.grid else 1
        return n * (self.samples if self.sampled else 1) * self.replicates


def _describe(value: Any) -> str:
    if isinstance(value, bool):
        return f"boolean {str(value).lower()}"
    if isinstance(value, (int, float)):
        return f"{type(value).__name__} {value!r}"
    if isinstance(value, str):
        return f"string {value!r}"
    return "a table" if isinstance(value, dict) else "an array"


def _hint(value: str, known: Iterable[str], otherwise: str) -> str:
    """``; did you mean 'x'?`` for a close match, else ``otherwise``."""
    close = difflib.get_close_matches(value, list(known), n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else otherwise


class _Check:
    def __init__(self, file: str) -> None:
        self.file = file

    def fail(self, field: str, reason: str) -> NoReturn:
        raise ScenarioError(self.file, field or "(top level)", " ".join(str(reason).split()))

    def keys(self, table: dict, path: str, allowed: Iterable[str]) -> None:
        allowed = tuple(allowed)
        for key in table:
            if key not in allowed:
                hint = _hint(key, allowed, f"; expected one of: {', '.join(sorted(allowed))}")
                self.fail(f"{path}.{key}" if path else key, f"unknown key {key!r}{hint}")

    def number(self, value: Any, field: str) -> float:
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or not math.isfinite(value)
        ):
            self.fail(field, f"expected a finite number, got {_describe(value)}")
        return value

    def integer(self, value: Any, field: str, lo: int = 0, hi: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(field, f"expected an integer, got {_describe(value)}")
        if value < lo:
            self.fail(field, f"{value} must be at least {lo}")
        if hi is not None and value > hi:
            self.fail(field, f"{value} must be at most {hi}")
        return value

    def table(self, value: Any, field: str) -> dict:
        if not isinstance(value, dict):
            self.fail(field, f"expected a table, got {_describe(value)}")
        return value


def _quoted(path: str) -> str:
    return f'"{path}"' if "." in path or "[" in path else path


def check_path(chk: _Check, path: str, field: str, faults: dict[str, dict], mode: str) -> None:
    """A field path a campaign may set: ``faults.NAME.KEY`` or a scenario field, not ignored by ``mode``."""
    parts = path.split(".")
    if parts[0] == "faults":
        if len(parts) != 3:
            chk.fail(field, f"{path!r}: a fault field is faults.NAME.KEY (NAME from [faults])")
        name, key = parts[1], parts[2]
        if name not in faults:
            known = ", ".join(sorted(faults)) or "none"
            chk.fail(field, f"{path!r}: no fault {name!r} in [faults] (defined: {known})")
        kind = faults[name].get("kind")
        allowed = (*FAULT_ROW_KEYS, *fault_params(str(kind)))
        if key not in allowed:
            chk.fail(
                field, f"{path!r}: a {kind} fault takes no {key!r} (it takes: {', '.join(allowed)})"
            )
        return
    root = parts[0].split("[")[0]
    if root not in SCENARIO_ROOTS:
        hint = _hint(root, SCENARIO_ROOTS, f" (fields under: {', '.join(SCENARIO_ROOTS)}, faults)")
        chk.fail(field, f"{path!r}: not a field a campaign varies{hint}")
    if "compare" in parts[1:2] and root == "estimator":
        chk.fail(field, f"{path!r}: a campaign point runs the scenario's own estimator only; "
                 "its comparators would be ignored")  # fmt: skip
    if mode == "reference" and root == "plant":
        chk.fail(field, f'{path!r}: {REFERENCE_PLANT}; use mode = "bus"')
    if mode == "reference" and root == "timing" and len(parts) == 2 and parts[1] in BUS_ONLY_TIMING:
        chk.fail(
            field, f'{path!r}: the reference runner has no wire and ignores it; use mode = "bus"'
        )


def _values(chk: _Check, raw: Any, field: str) -> tuple:
    if isinstance(raw, list):
        if not raw:
            chk.fail(field, "needs at least one value")
        return tuple(raw)
    if isinstance(raw, dict):
        chk.keys(raw, field, RANGES)
        if len(raw) != 1:
            chk.fail(field, f"give one of {', '.join(RANGES)} = [first, last, count]")
        ((kind, args),) = raw.items()
        f = f"{field}.{kind}"
        if not isinstance(args, list) or len(args) != 3:
            chk.fail(f, "expected [first, last, count]")
        a, b = chk.number(args[0], f), chk.number(args[1], f)
        n = chk.integer(args[2], f, lo=1)
        if n > MAX_POINTS:  # before building them
            chk.fail(f, f"count {n:,} is more than the {MAX_POINTS:,} points a campaign may have")
        if kind == "geomspace" and not (a > 0 and b > 0):
            chk.fail(f, "geomspace needs positive first and last values")
        if n == 1:
            return (float(a),)
        if kind == "linspace":
            return tuple(float(a + (b - a) * i / (n - 1)) for i in range(n))
        return tuple(float(a * (b / a) ** (i / (n - 1))) for i in range(n))
    chk.fail(
        field,
        f"expected an array of values or a table {{linspace|geomspace = [first, last, count]}}, got {_describe(raw)}",
    )


def _sampled(chk: _Check, path: str, raw: Any, field: str) -> Sampled:
    raw = chk.table(raw, field)
    chk.keys(raw, field, DISTRIBUTIONS)
    if len(raw) != 1:
        chk.fail(field, f"give one of {', '.join(DISTRIBUTIONS)}")
    ((dist, args),) = raw.items()
    f = f"{field}.{dist}"
    if not isinstance(args, list) or not args:
        chk.fail(f, "expected an array")
    if dist == "choice":
        return Sampled(path, dist, tuple(args))
    if len(args) != 2:
        chk.fail(f, "expected [low, high]")
    lo: float  # an int for "integers"
    hi: float
    if dist == "integers":
        lo, hi = (chk.integer(a, f"{f}[{i}]", *INT64) for i, a in enumerate(args))
    else:
        lo, hi = chk.number(args[0], f), chk.number(args[1], f)
    if not lo <= hi:
        chk.fail(f, f"low {lo} is above high {hi}")
    if dist == "log_uniform" and not lo > 0:
        chk.fail(f, "log_uniform needs a positive low")
    if dist == "uniform" and not math.isfinite(hi - lo):
        chk.fail(f, f"the range {hi:g} - {lo:g} is not a finite number (numpy draws none)")
    return Sampled(path, dist, (lo, hi))


def _check_size(chk: _Check, grid: list[tuple[str, tuple]], samples: int, replicates: int) -> None:
    """Refuse, before any point is built, a campaign of more than :data:`MAX_POINTS` points,
    naming the field that takes it over (the grid fields in order, then the samples, then the
    replicates)."""
    factors = [(f"grid.{_quoted(k)}", len(v), f"{len(v):,}") for k, v in grid]
    factors += [("sample.count", samples, f"{samples:,} samples"),
                ("replicates", replicates, f"{replicates:,} replicates")]  # fmt: skip
    total, parts = 1, []
    for field, n, text in factors:
        if n == 1 and field != "replicates":
            continue
        total *= n
        parts.append(text)
        if total > MAX_POINTS:
            chk.fail(
                field,
                f"the campaign would have {total:,} points ({' x '.join(parts)}"
                f"{' x ...' if field != 'replicates' else ''}), more than the {MAX_POINTS:,} "
                "a campaign may have; split it into several campaigns",
            )


def load_spec(path: str | Path) -> CampaignSpec:
    """Read and validate a campaign file. Raises :class:`ScenarioError` (one line)."""
    from hil_scenarios.loader import load_scenario

    p = Path(path)
    file = textfile.shown(path)  # one line in messages, whatever the name holds
    chk = _Check(file)
    try:
        text = textfile.read_text(p, "campaign")
    except textfile.InputFileError as exc:
        chk.fail("file", exc.reason)
    try:
        data = textfile.loads_toml(text)
    except textfile.TomlDepthError as exc:
        chk.fail(exc.field, exc.reason)
    except tomllib.TOMLDecodeError as exc:
        chk.fail("toml", f"TOML syntax error: {exc}")
    chk.keys(data, "", TOP_KEYS)
    if "scenario" not in data:
        chk.fail("scenario", "missing required key: the base scenario file")
    if not isinstance(data["scenario"], str) or not data["scenario"]:
        chk.fail("scenario", f"expected a file name, got {_describe(data['scenario'])}")
    scen_path = Path(data["scenario"])
    if not scen_path.is_absolute():
        scen_path = p.parent / scen_path
    why = textfile.not_regular(scen_path)
    if why == "no such file":
        chk.fail("scenario", f"{data['scenario']!r}: no such file (looked for {scen_path})")
    if why is not None:
        chk.fail("scenario", f"{data['scenario']!r}: {why}")
    base = load_scenario(scen_path)  # its own one-line errors name the scenario file
    mode = data.get("mode", "reference")
    if mode not in MODES:
        chk.fail("mode", f"{mode!r} is not one of {', '.join(repr(m) for m in MODES)}")
    if mode == "reference" and base.plant.physical:
        chk.fail("mode", f"the base scenario has [plant] model = {base.plant.model!r}: "
                 f'{REFERENCE_PLANT}; use mode = "bus"')  # fmt: skip
    if mode == "reference" and getattr(base, "network", None) is not None:
        chk.fail("mode", 'the base scenario has a [network]: the reference runner has no DC '
                 'network; use mode = "bus"')  # fmt: skip
    if mode == "reference":
        for spec in base.fault_specs:
            if spec.kind not in REFERENCE_FAULTS:
                chk.fail("mode", f"the base scenario's faults[{spec.index}] ({spec.kind}) is not "
                         "modelled by the reference runner (node_loss only); use mode = \"bus\"")  # fmt: skip
    name = data.get("name", p.stem)
    if not isinstance(name, str) or not name:
        chk.fail("name", f"expected a non-empty string, got {_describe(name)}")
    if not name.isprintable() or len(name) > 200:
        # it heads the progress line, the summary and the maps: one line of text
        chk.fail("name", f"{name[:40]!r}: must be one line of printable text, at most 200 long")
    description = data.get("description", "")
    if not isinstance(description, str):
        chk.fail("description", f"expected a string, got {_describe(description)}")
    seed = chk.integer(data.get("seed", 0), "seed")
    replicates = chk.integer(data.get("replicates", 1), "replicates", lo=1)

    metrics_raw = data.get("metrics", list(DEFAULT_METRICS))
    if not isinstance(metrics_raw, list) or not metrics_raw:
        chk.fail("metrics", "expected a non-empty array of metric names")
    metrics: list[str] = []
    for i, m in enumerate(metrics_raw):
        f = f"metrics[{i}]"
        if not isinstance(m, str) or m not in METRICS:
            hint = _hint(str(m), METRICS, f"; expected one of: {', '.join(METRICS)}")
            chk.fail(f, f"unknown metric {m!r}{hint}")
        if mode not in METRICS[m][1]:
            chk.fail(f, f"{m!r} is a bus figure; mode {mode!r} has none")
        if m in metrics:
            chk.fail(f, f"{m!r} is listed twice")
        metrics.append(m)

    faults: dict[str, dict[str, Any]] = {}
    for fname, row in chk.table(data.get("faults", {}), "faults").items():
        f = f"faults.{fname}"
        row = chk.table(row, f)
        kind = row.get("kind")
        if kind is None:
            chk.fail(f"{f}.kind", "missing required key")
        if kind not in kind_names():
            chk.fail(
                f"{f}.kind", f"unknown fault kind {kind!r}{_hint(str(kind), kind_names(), '')}"
            )
        if mode == "reference" and kind not in REFERENCE_FAULTS:
            chk.fail(f"{f}.kind", f"{kind!r} is not modelled by the reference runner "
                     "(node_loss only) and would be ignored; use mode = \"bus\"")  # fmt: skip
        chk.keys(row, f, ("kind", *FAULT_ROW_KEYS, *fault_params(kind)))
        faults[fname] = dict(row)

    fixed: dict[str, Any] = {}
    for key, value in chk.table(data.get("set", {}), "set").items():
        check_path(chk, key, f"set.{_quoted(key)}", faults, mode)
        fixed[key] = value
    grid: list[tuple[str, tuple]] = []
    for key, raw in chk.table(data.get("grid", {}), "grid").items():
        field = f"grid.{_quoted(key)}"
        check_path(chk, key, field, faults, mode)
        if key in fixed:
            chk.fail(field, f"{key!r} is also in [set]")
        grid.append((key, _values(chk, raw, field)))
    sample_tbl = chk.table(data.get("sample", {}), "sample")
    samples = 0
    sampled: list[Sampled] = []
    for key, raw in sample_tbl.items():
        if key == "count":
            samples = chk.integer(raw, "sample.count", lo=1)
            continue
        field = f"sample.{_quoted(key)}"
        check_path(chk, key, field, faults, mode)
        if key in fixed or key in dict(grid):
            chk.fail(field, f"{key!r} is also in [{'set' if key in fixed else 'grid'}]")
        sampled.append(_sampled(chk, key, raw, field))
    if sampled and not samples:
        chk.fail("sample.count", "missing required key: how many random samples to draw")
    if samples and not sampled:
        chk.fail("sample", "count is given but no field to sample")
    _check_size(chk, grid, samples if sampled else 1, replicates)

    digest = hashlib.blake2b(digest_size=8)
    for part in (text, base.text, *(t for _, t in base.files)):
        digest.update(part.encode())
        digest.update(b"\0")
    return CampaignSpec(
        name=name,
        description=description,
        source=file,
        text=text,
        scenario_path=scen_path,
        base_text=base.text,
        base_files=base.files,
        mode=mode,
        seed=seed,
        replicates=replicates,
        metrics=tuple(metrics),
        fixed=fixed,
        faults=faults,
        grid=tuple(grid),
        samples=samples,
        sampled=tuple(sampled),
        digest=digest.hexdigest(),
    )
