"""The plant: the BESSs' SoC dynamics (:mod:`.soc`) and the nodes' load profiles (:mod:`.loads`).

Pure models of what the nodes control, no bus and no log. May import: numpy, ``bms_node``,
``hil_scenarios.model``; nothing of ``bus_sim`` (the scenario loader evaluates a load profile
through :mod:`.loads`, the tick engine and the reference runner step :mod:`.soc`).
"""
