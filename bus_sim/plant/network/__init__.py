"""The DC resistive network the BESSs supply (``[network]``, hil_scenarios/network.py).

:mod:`.droop`: the laws at a bus (the converters' droop, the loads' models); :mod:`.flow`: the
power flow over the buses (``scipy.sparse``, Newton with a reused factorisation); :mod:`.run`:
the flow in the plant's loop, one solve per plant sub-step between the model's converter and
its battery (bus_sim/core/plantrun.py). The design: docs/plant.md "The DC network"; the
control law: docs/DESIGN.md "The DC network's control law".
"""

from bus_sim.plant.network.run import BUS_VOLTAGE, NetworkOutput, NetworkRun

__all__ = ["BUS_VOLTAGE", "NetworkOutput", "NetworkRun"]
