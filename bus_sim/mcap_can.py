"""Former home of bess-hil's MCAP code, kept so that ``from bus_sim.mcap_can import ...`` works.

Everything lives in :mod:`bus_sim.mcaplog` (one module per job, on the ``mcap`` package).
"""

from bus_sim.mcaplog import *  # noqa: F403
from bus_sim.mcaplog import __all__  # noqa: F401
