"""What a plant model declares to the scenario loader (:mod:`hil_scenarios.plant`): its name,
its keys and the parse of one BESS's parameters (:class:`PlantModelDecl`), and what that parse
is given (:class:`PlantRow`)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class PlantRow:
    """What a model's parse gets for one BESS: the loader's context (``ctx.fail(field,
    reason)`` and its typed getters), the merged table (the parameter set's values, then
    ``[plant]``, then the node's own ``plant`` table), where each key was written
    (:meth:`field`), and the node (index, id, and its proportional rating, 1/h)."""

    ctx: Any
    table: Mapping[str, Any]
    fields: Mapping[str, str]
    index: int
    node_id: int
    units: str
    capacity_kwh: float | None  # the node's capacity_kwh (units = "kwh"), else None

    def field(self, key: str) -> str:
        """The field path of ``key`` as written (``plant.r0``, ``nodes[1].plant.v_nom``)."""
        return self.fields.get(key, f"plant.{key}")


@dataclass(frozen=True)
class PlantModelDecl:
    """A plant model's declaration: its name, the keys of ``[plant]`` it takes (besides
    ``model``), the keys a node may override, and ``parse(row) -> params`` (one BESS)."""

    name: str
    keys: tuple[str, ...] = ()
    node_keys: tuple[str, ...] = ()
    parse: Callable[[PlantRow], Any] | None = None
    #: defaults a ``[plant]`` table starts from, by parameter-set name (``parameter_set``)
    sets: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    #: True: the model is the paper's ideal integrator (no physical outputs in the log)
    ideal: bool = False
