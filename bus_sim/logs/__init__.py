"""The run's MCAP log: written (:mod:`.runlog`, its ``/signals`` JSON :mod:`.signals_json`),
self-contained (:mod:`.logformat`: the files a run read, the format version) and read back into
a :class:`.trace.Trace` of what crossed the bus (:mod:`.log_trace`, :mod:`.log_state`).

:mod:`.trace` is the time series of one run, whoever produced it (a log read back, the
reference runner). May import: :mod:`bus_sim.mcaplog`, :mod:`bus_sim.plant`,
:mod:`bus_sim.faults`, the helpers at the top of ``bus_sim``, ``bms_node``, ``dbc``,
``hil_scenarios``; not the deprecated :mod:`bus_sim.mcap_can`.
"""
