"""Plant models behind one interface, chosen per scenario (``[plant] model = "..."``).

A model is a module (or any object) with, in the python-control style, pure functions of
``(t, x, u, params)`` over all BESSs at once, and no loop of its own (the tick engine,
bus_sim/core/plantrun.py, loops over the sub-steps and ticks):

``params(spec, scenario) -> params``
    the ``params`` argument of the others, built once per run from the scenario's
    :class:`hil_scenarios.plant.PlantSpec` (per-BESS arrays), for the model's own sub-step
    of a tick; ``with_step(params, h_h)`` gives the same for sub-steps of ``h_h`` hours;
``substeps(params) -> int``
    the model's own sub-steps per tick;
``initial(params, soc0) -> x``
    the state at t = 0 from the initial SoC (fractions, shape (n,)); ``x`` has shape
    (n, nx), its column 0 the SoC;
``update(t, x, u, params) -> x``
    the state after one sub-step with the set-points ``u`` (proportional power, 1/h,
    positive = discharge) held (discrete time, as python-control's ``updfcn``);
``output(t, x, u, params) -> PlantOutput``
    what the plant does over that sub-step (as python-control's ``outfcn``);
``step(t, x, u, params) -> (x, PlantOutput)``
    both at once (one evaluation of the sub-step; the engine calls this one).

t is in hours. Shipped: :mod:`.ideal` (the paper's integrator, the default) and
:mod:`.thevenin`. Users add models through the ``bess_hil.plant`` entry points
(:mod:`hil_scenarios.plant`): the entry point's object is the model, and its ``declaration``
the scenario layer's :class:`hil_scenarios.plant_decl.PlantModelDecl`.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

from bus_sim.plant.models.output import PlantOutput
from hil_scenarios.plant import user_models

__all__ = ["PlantOutput", "model_for"]


def _shipped() -> dict[str, ModuleType]:
    from bus_sim.plant.models import ideal, thevenin

    return {"ideal": ideal, "thevenin": thevenin}


def model_for(name: str) -> Any:
    """The model named ``name``: a shipped one or a ``bess_hil.plant`` entry point's (the
    scenario loader has checked the name: it read the entry points then)."""
    shipped = _shipped()
    if name in shipped:
        return shipped[name]
    users = user_models()
    if name in users:
        return users[name]
    raise KeyError(f"no plant model {name!r}")
