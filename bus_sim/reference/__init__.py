"""The reference runner: all nodes at once, no CAN (:mod:`.runner`, ``bess-hil simulate``), with
event-triggered Est for the whole network (:mod:`.event`).

The tick engine reads the reference's loss times from here, so it sits below
:mod:`bus_sim.core`. May import: :mod:`bus_sim.plant`, :mod:`bus_sim.faults`,
:mod:`bus_sim.logs` (its :class:`~bus_sim.logs.trace.Trace`), the layers below those,
``bms_node``, ``hil_scenarios``.
"""
