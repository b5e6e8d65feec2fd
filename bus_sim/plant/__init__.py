"""The plant: the BESSs' SoC dynamics (:mod:`.soc`), the plant models behind one interface
(:mod:`.models`: ideal, thevenin, and users' through entry points) and the nodes' load profiles
(:mod:`.loads`).

Pure models of what the nodes control, no bus and no log. May import: numpy, ``bms_node``,
``hil_scenarios.model``, ``hil_scenarios.plant*`` (a model's parameters, checked by the
scenario loader) and ``hil_scenarios.loads`` (a profile's semantics, which the scenario
loader evaluates without bus_sim); nothing of ``bus_sim`` (the tick engine and the reference
runner evaluate every node's load through :class:`.loads.LoadSet` and step :mod:`.soc`).
"""
