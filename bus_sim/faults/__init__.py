"""Faults and attacks a run applies: the scenario's fault kinds, frame loss included
(:mod:`.kinds`), attacks on the estimators' frames (:mod:`.attacks`) and hostile frames as
``inject`` hooks of the tick engine (:mod:`.hostile`).

The per-frame rules, from the specs the scenario loader parsed (``scenario.fault_specs``: kinds,
typed parameters and windows are the scenario layer's, hil_scenarios/faults.py); the tick engine
(:mod:`bus_sim.core`) applies them.
May import: ``bms_node``, ``dbc``, ``hil_scenarios``; of ``bus_sim`` the helpers at its top only
(:mod:`bus_sim.busload`, :mod:`bus_sim.optional`, :mod:`bus_sim.outpath`,
:mod:`bus_sim.progress`).
"""
