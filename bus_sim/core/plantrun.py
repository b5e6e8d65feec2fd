"""The plant model's loop: sub-steps and ticks of the scenario's model (bus_sim/plant/models/).

:class:`PlantRun` holds the state ``x`` of every BESS and advances it over a tick of ``dt_h``
hours in the model's own sub-steps (``substeps(params)``: 1 for the ideal plant, the
``[plant] substeps`` of the Thevenin plant), the set-points held, calling the model's pure
``step(t, x, u, params)``. The limits that acted in any sub-step go to the converters' guard
(:meth:`bus_sim.core.plantguard.PlantGuard.limits`: events on their onset, counts).
:meth:`PlantRun.output` is what the plant does over the first sub-step from now, for the
ground truth. With a ``[network]`` the sub-step is the network's
(:class:`bus_sim.plant.network.NetworkRun`: the power flow between the model's converter and
its battery) and :attr:`PlantRun.network` is it (None without one).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from bus_sim.plant.models import model_for
from bus_sim.plant.models.output import PlantOutput

if TYPE_CHECKING:
    from bus_sim.core.plantguard import PlantGuard
    from bus_sim.plant.network import NetworkRun
    from hil_scenarios.model import Scenario


class PlantRun:
    """The scenario's plant model and its state (see the module docstring)."""

    def __init__(self, scenario: Scenario, guard: PlantGuard) -> None:
        spec = scenario.plant
        self.physical = spec.physical
        self.model: Any = model_for(spec.model)
        self.guard = guard
        self.base = self.model.params(spec, scenario)
        self.n_sub = int(self.model.substeps(self.base))
        self.period_h = scenario.timing.period_h
        self._h: float | None = None
        self._p = self.base
        soc0 = np.array([node.soc0 for node in scenario.nodes], dtype=float)
        self.x = self.model.initial(self.base, soc0)
        self.network: NetworkRun | None = None
        if getattr(scenario, "network", None) is not None:
            from bus_sim.plant.network import NetworkRun

            self.network = NetworkRun(scenario, self.model, guard.rating, guard.emit)

    @property
    def soc(self) -> np.ndarray:
        """E_i now (fractions)."""
        return self.x[:, 0]

    def _params(self, h_h: float) -> Any:
        if h_h != self._h:
            self._h = h_h
            self._p = self.model.with_step(self.base, h_h)
        return self._p

    def advance(self, power: np.ndarray, dt_h: float, t_h: float) -> np.ndarray:
        """The plant over ``dt_h`` hours from ``t_h`` with the set-points ``power`` (1/h)
        held; returns the SoC after it."""
        n = self.n_sub
        h_h = dt_h / n
        p = self._params(h_h)
        soc_before = self.soc
        step = self.model.step if self.network is None else self.network.step
        x = self.x
        acting: dict[str, np.ndarray] = {}
        for j in range(n):
            x, out = step(t_h + j * h_h, x, power, p)
            for reason, mask in out.limits.items():
                was = acting.get(reason)
                acting[reason] = mask if was is None else was | mask
        self.x = x
        self.guard.limits(acting, power, soc_before)
        return self.soc

    def output(self, t_h: float, power: np.ndarray) -> PlantOutput:
        """What the plant does over its first sub-step from now with ``power`` held."""
        if self.network is not None:
            return self.network.output(t_h, self.x, power, self._params(self.period_h / self.n_sub))
        return self.model.output(t_h, self.x, power, self._params(self.period_h / self.n_sub))
