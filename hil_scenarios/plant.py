"""The ``[plant]`` table of a scenario: which plant model the simulator steps, and its parameters.

A plant model is a kind (:class:`hil_scenarios.registry.Registry` :data:`MODELS`): each one
declares its name and how a ``[plant]`` table (and a node's own ``[[nodes]] plant = {...}``
overrides) becomes its typed parameters, one per BESS, so the loader checks a scenario without
importing the simulator. Shipped: ``ideal`` (the paper's integrator dE_i/dt = -P_i, the
default, no parameters) and ``thevenin`` (:mod:`hil_scenarios.plant_thevenin`). The model's
equations are the simulator's (bus_sim/plant/models/).

A user adds a model through the python entry-point group ``bess_hil.plant``
(:data:`ENTRY_POINT_GROUP`): each entry point names an object with a ``declaration`` attribute
(a :class:`PlantModelDecl` of the entry point's name) and the model's functions (the protocol
of bus_sim/plant/models/). The shipped models are declared in that group too
(pyproject.toml) and registered here without loading it. Entry points are read the first time a scenario names a model
that is not shipped, and a broken one is a one-line scenario error naming it.

Every bad key or value is one :class:`dbc.errors.ScenarioError` line naming the field
(``plant.model``, ``plant.r0``, ``nodes[2].plant.v_nom``), exit code 2 on the command line.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any

from hil_scenarios.plant_decl import PlantModelDecl, PlantRow
from hil_scenarios.plant_thevenin import DECLARATION as THEVENIN
from hil_scenarios.registry import Registry

__all__ = ["ENTRY_POINT_GROUP", "MODELS", "PlantModelDecl", "PlantRow", "PlantSpec", "parse_plant"]

#: The python entry-point group of user plant models.
ENTRY_POINT_GROUP = "bess_hil.plant"
#: The model a scenario without ``[plant]`` runs.
DEFAULT_MODEL = "ideal"


@dataclass(frozen=True)
class PlantSpec:
    """The plant of a scenario: ``model`` and, per BESS in node order, its typed parameters
    (``params``; empty for ``ideal``); ``raw`` is the ``[plant]`` table as written."""

    model: str = DEFAULT_MODEL
    params: tuple[Any, ...] = ()
    raw: Mapping[str, Any] = field(default_factory=dict, hash=False)

    @property
    def physical(self) -> bool:
        """A model other than the ideal integrator (the log carries voltage and current)."""
        decl = MODELS.get(self.model)
        return not (decl is not None and decl.ideal)


IDEAL = PlantSpec()

MODELS: Registry[PlantModelDecl] = Registry("plant model")
MODELS.register(PlantModelDecl("ideal", ideal=True))
MODELS.register(THEVENIN)
_entry_points_read = False


def user_models() -> dict[str, Any]:
    """The objects of the ``bess_hil.plant`` entry points, by declared name (loaded once)."""
    return dict(_USER)


_USER: dict[str, Any] = {}


def _read_entry_points(ctx: Any, field_name: str) -> None:
    global _entry_points_read
    if _entry_points_read:
        return
    _entry_points_read = True
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in MODELS:
            continue  # a shipped model (registered above) or one read already
        try:
            obj = ep.load()
            decl = obj.declaration
        except Exception as exc:  # a user's package: any failure is its own one line
            _entry_points_read = False
            ctx.fail(field_name, f"plant model entry point {ep.name!r} ({ep.value}) failed: {exc}")
        if not isinstance(decl, PlantModelDecl) or decl.name != ep.name:
            _entry_points_read = False
            ctx.fail(
                field_name,
                f"plant model entry point {ep.name!r} ({ep.value}) has no PlantModelDecl "
                f"named {ep.name!r} as its declaration",
            )
        MODELS.register(decl)
        _USER[decl.name] = obj


def parse_plant(
    ctx: Any,
    data: Mapping[str, Any],
    node_ids: Sequence[int],
    units: str,
    capacities: Sequence[float | None],
) -> PlantSpec:
    """The ``[plant]`` table of ``data`` (absent: the ideal plant) and the nodes' own
    ``plant`` tables, checked against the model's declaration; one spec."""
    raw_nodes = data.get("nodes", [])
    if "plant" not in data:
        for i, node in enumerate(raw_nodes):
            if isinstance(node, dict) and "plant" in node:
                ctx.fail(f"nodes[{i}].plant", "needs a [plant] table naming a model")
        return IDEAL
    tbl = ctx.table(data["plant"], "plant")
    model = ctx.str_(tbl, "model", "plant", DEFAULT_MODEL)
    if model not in MODELS:
        _read_entry_points(ctx, "plant.model")
    model = ctx.choice(model, MODELS.names(), "plant.model", "plant model")
    decl = MODELS[model]
    if decl.parse is None:
        for key in tbl:
            if key != "model":
                ctx.fail(f"plant.{key}", f"the {model} plant takes no parameters")
    ctx.check_keys(tbl, "plant", ("model", *decl.keys))
    if decl.parse is None:
        for i, node in enumerate(raw_nodes):
            if isinstance(node, dict) and "plant" in node:
                ctx.fail(f"nodes[{i}].plant", f"the {model} plant takes no parameters")
        return PlantSpec(model=model, params=(), raw=dict(tbl))
    base: dict[str, Any] = {}
    set_fields: dict[str, str] = {}
    if decl.sets:
        name = ctx.str_(tbl, "parameter_set", "plant", next(iter(decl.sets)))
        name = ctx.choice(name, decl.sets, "plant.parameter_set", "parameter set")
        base = dict(decl.sets[name])
        base["parameter_set"] = name
        set_fields = {key: f"plant.parameter_set ({name}).{key}" for key in base}
    params = []
    for i, nid in enumerate(node_ids):
        own = raw_nodes[i].get("plant", {}) if isinstance(raw_nodes[i], dict) else {}
        own = ctx.table(own, f"nodes[{i}].plant")
        ctx.check_keys(own, f"nodes[{i}].plant", decl.node_keys)
        merged = {**base, **tbl, **own}
        merged.pop("model", None)
        fields = {
            **set_fields,
            **{k: f"plant.{k}" for k in tbl},
            **{k: f"nodes[{i}].plant.{k}" for k in own},
        }
        row = PlantRow(ctx, merged, fields, i, nid, units, capacities[i])
        params.append(decl.parse(row))
    return PlantSpec(model=model, params=tuple(params), raw=dict(tbl))
