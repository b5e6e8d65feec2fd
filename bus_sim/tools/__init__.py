"""Tools on a recorded log: replay onto a python-can bus (:mod:`.replay`, ``bess-hil replay``)
and its decoded signals as CSV (:mod:`.decoded_csv`, ``bess-hil export --decoded``).

May import: ``bms_node``, ``dbc``, python-can; of ``bus_sim`` the helpers at its top only
(:mod:`bus_sim.optional`, :mod:`bus_sim.outpath`). The command line calls them.
"""
