"""Former home of bess-hil's MCAP code, kept so that ``from bus_sim.mcap_can import ...`` works.

Deprecated: importing it warns (:class:`DeprecationWarning`). Everything lives in
:mod:`bus_sim.mcaplog` (one module per job, on the ``mcap`` package); import from there. The
product does not import this module. The logger ``bus_sim.mcap_can`` keeps its name.
"""

import warnings

from bus_sim.mcaplog import *  # noqa: F403
from bus_sim.mcaplog import __all__  # noqa: F401

warnings.warn(
    "bus_sim.mcap_can is deprecated: import from bus_sim.mcaplog",
    DeprecationWarning,
    stacklevel=2,
)
