"""Faults and attacks a run applies: the scenario's fault kinds, frame loss included
(:mod:`.kinds`), attacks on the estimators' frames (:mod:`.attacks`) and hostile frames as
``inject`` hooks of the tick engine (:mod:`.hostile`).

The parameters, windows and per-frame rules; the tick engine (:mod:`bus_sim.core`) applies them.
May import: ``bms_node``, ``dbc``; of ``bus_sim`` the helpers at its top only
(:mod:`bus_sim.busload`, :mod:`bus_sim.optional`, :mod:`bus_sim.outpath`,
:mod:`bus_sim.progress`).
"""
