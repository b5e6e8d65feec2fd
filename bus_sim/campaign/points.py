"""The points of a campaign: grid x samples x replicates, each a scenario and its own seed.

Order: the grid's combinations (first field slowest), for each the random samples (drawn once
from the campaign seed, the same for every grid combination), for each the replicates. A
point's ``key`` names its field values and replicate (the table's resume key); its ``seed``
is derived from the campaign seed and the key alone (BLAKE2b), so it does not depend on the
order, the executor or which points ran before. The seed goes into every campaign fault that
takes one and does not set it.

Each point's scenario is the base scenario's document with ``[set]``, the point's values and
the campaign faults applied, written back as TOML (:mod:`bus_sim.campaign.tomlw`) and
validated by the scenario loader, so a bad value gets the scenario's one-line error, named by
its point and field.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import re
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - python 3.10
    import tomli as tomllib

from bus_sim.campaign.spec import CampaignSpec, fault_params
from bus_sim.campaign.tomlw import dumps
from dbc.errors import ScenarioError

#: Field roots each estimator kind ignores (a campaign varying one is an error).
IGNORED_BY_KIND = {
    "ppc": ("estimator.linear", "estimator.prescribed_time"),
    "linear": ("estimator.prescribed_time", "estimator.k", "estimator.power.k", "estimator.soc.k"),
    "prescribed_time": (
        "estimator.linear",
        "estimator.k",
        "estimator.power.k",
        "estimator.soc.k",
        "estimator.on_escape",
    ),  # fmt: skip
}
_INDEX = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)\[(\d+)\]$")


@dataclass(frozen=True)
class Task:
    """One point, self-contained (picklable, no file needed): what a worker runs."""

    index: int
    key: str
    params: dict[str, Any]
    replicate: int
    seed: int
    text: str  # the point's scenario
    source: str  # names it in messages
    files: tuple[tuple[str, str], ...]  # the files it reads (load CSVs), embedded
    mode: str
    metrics: tuple[str, ...]


def point_key(params: dict[str, Any], replicate: int) -> str:
    """Canonical text of a point's values and replicate (floats as repr: exact)."""
    return json.dumps([[p, v] for p, v in params.items()] + [["replicate", replicate]],
                      separators=(",", ":"))  # fmt: skip


def point_seed(campaign_seed: int, key: str) -> int:
    """The point's own seed, 0 .. 2**63 - 1, from the campaign seed and its key only."""
    digest = hashlib.blake2b(f"{campaign_seed}|{key}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big") >> 1


def _draw(rng: np.random.Generator, dist: str, args: tuple) -> Any:
    if dist == "uniform":
        return float(rng.uniform(args[0], args[1]))
    if dist == "log_uniform":
        return float(np.exp(rng.uniform(np.log(args[0]), np.log(args[1]))))
    if dist == "integers":
        return int(rng.integers(args[0], args[1], endpoint=True))
    return args[int(rng.integers(len(args)))]  # choice


def values(spec: CampaignSpec) -> list[tuple[dict[str, Any], int]]:
    """(field values, replicate) of every point, in campaign order."""
    combos = list(itertools.product(*(v for _, v in spec.grid))) if spec.grid else [()]
    names = [p for p, _ in spec.grid]
    rng = np.random.default_rng([spec.seed, 0x5A4D])
    draws = [
        {s.path: _draw(rng, s.dist, s.args) for s in spec.sampled} for _ in range(spec.samples)
    ] or [{}]
    return [
        ({**dict(zip(names, combo)), **draw}, r)
        for combo in combos
        for draw in draws
        for r in range(spec.replicates)
    ]


def _assign(doc: dict[str, Any], path: str, value: Any) -> None:
    """Set scenario field ``path`` (``a.b``, ``nodes[2].soc0``) in ``doc``, making tables."""
    parts = path.split(".")
    node: Any = doc
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        m = _INDEX.match(part)
        if m:
            name, idx = m.group(1), int(m.group(2))
            seq = node.get(name) if isinstance(node, dict) else None
            if not isinstance(seq, list) or idx >= len(seq):
                have = len(seq) if isinstance(seq, list) else 0
                raise KeyError(f"{'.'.join(parts[: i + 1])}: the scenario has {have} {name}")
            if last:
                seq[idx] = value
                return
            node = seq[idx]
            continue
        if not isinstance(node, dict):
            raise KeyError(f"{'.'.join(parts[:i])} is not a table")
        if last:
            node[part] = value
            return
        node = node.setdefault(part, {})


def _ignored(kind: str, path: str) -> bool:
    return any(path == r or path.startswith(r + ".") for r in IGNORED_BY_KIND.get(kind, ()))


def build_points(spec: CampaignSpec) -> list[Task]:
    """Every point of ``spec`` as a :class:`Task`, each scenario validated (one-line errors)."""
    from bus_sim.faults.attacks import attack_specs
    from bus_sim.faults.kinds import fault_specs, loss_specs
    from hil_scenarios.loader import loads_scenario

    base_doc = tomllib.loads(spec.base_text)
    n_base = len(base_doc.get("faults", []))
    names = list(spec.faults)
    files = dict(spec.base_files)
    tasks = []
    for index, (params, replicate) in enumerate(values(spec)):
        key = point_key(params, replicate)
        seed = point_seed(spec.seed, key)
        assign = ", ".join(f"{p} = {v!r}" for p, v in params.items()) or "base"
        where = (
            f"point {index} ({assign}{f', replicate {replicate}' if spec.replicates > 1 else ''})"
        )
        doc = copy.deepcopy(base_doc)
        rows = copy.deepcopy(spec.faults)
        for path, value in {**spec.fixed, **params}.items():
            parts = path.split(".")
            try:
                if parts[0] == "faults":
                    rows[parts[1]][parts[2]] = value
                else:
                    _assign(doc, path, value)
            except KeyError as exc:
                raise ScenarioError(spec.source, where, exc.args[0]) from None
        for row in rows.values():
            if "seed" in fault_params(str(row["kind"])) and "seed" not in row:
                row["seed"] = seed
        if rows:
            doc["faults"] = [*doc.get("faults", []), *rows.values()]
        text = dumps(doc)
        source = f"<{spec.name} point {index}>"
        try:
            scenario = loads_scenario(
                text, source, base_dir=spec.scenario_path.parent, files=files,
                bus=spec.mode != "reference",
            )  # fmt: skip
            fault_specs(scenario)
            loss_specs(scenario)
            attack_specs(scenario)  # forge, replay, compromised: as the run checks them
        except ScenarioError as exc:
            raise ScenarioError(spec.source, where, f"{_spec_field(exc.field, n_base, names)}: "
                                f"{exc.reason}") from exc  # fmt: skip
        except ValueError as exc:
            raise ScenarioError(spec.source, where, str(exc)) from exc
        kind = scenario.estimator.kind
        for path in (*spec.fixed, *params):
            if _ignored(kind, path):
                raise ScenarioError(spec.source, where, f"{path}: the {kind} estimator ignores it")
        tasks.append(
            Task(
                index,
                key,
                params,
                replicate,
                seed,
                text,
                source,
                spec.base_files,
                spec.mode,
                spec.metrics,
            )  # fmt: skip
        )
    return tasks


def _spec_field(field: str, n_base: int, names: list[str]) -> str:
    """``faults[j].rate`` of a point's scenario -> ``faults.NAME.rate`` for a campaign fault."""
    m = re.match(r"^faults\[(\d+)\](.*)$", field)
    if m and int(m.group(1)) >= n_base:
        j = int(m.group(1)) - n_base
        if j < len(names):
            return f"faults.{names[j]}{m.group(2)}"
    return field
