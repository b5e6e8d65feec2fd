"""Former home of bess-hil's exception hierarchy, kept so that ``from bms_node.errors import ...``
works for one release.

Deprecated: importing it warns (:class:`DeprecationWarning`). The hierarchy lives at the bottom
of the package tree, in :mod:`dbc.errors`; import from there.
"""

import warnings

from dbc.errors import *  # noqa: F403
from dbc.errors import __all__  # noqa: F401

warnings.warn(
    "bms_node.errors is deprecated: import from dbc.errors",
    DeprecationWarning,
    stacklevel=2,
)
