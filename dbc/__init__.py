"""The DBC file of bess-hil: every frame on the bus, for every node-ID 1..127.

``bess_hil.dbc`` is generated from the layout in :mod:`dbc.layout` by :mod:`dbc.generate`
(``python -m dbc.generate``); edit the layout, not the file.

``BESS_HIL_DBC``: when this environment variable is set (and not empty), :func:`dbc_path`
returns it instead of the installed file, so every command (and the codec,
:func:`bms_node.codec.get_codec`) loads that DBC. It must define the same messages and signals
as the installed one (e.g. an edited copy with other comments or cycle times); a file that
does not match what the code expects is refused with one line naming the problem
(:class:`bms_node.errors.DbcError`).
"""

from __future__ import annotations

import os
from pathlib import Path

DBC_PATH: Path = Path(__file__).with_name("bess_hil.dbc")
#: Environment variable naming another DBC file to load instead of the installed one.
ENV_VAR = "BESS_HIL_DBC"


def dbc_path() -> Path:
    """The DBC to load: ``$BESS_HIL_DBC`` if set, else the installed ``bess_hil.dbc``."""
    chosen = os.environ.get(ENV_VAR)
    return Path(chosen) if chosen else DBC_PATH
