"""The bus contract of bess-hil: the DBC file and the CAN protocol layer, at the bottom of the tree.

- ``bess_hil.dbc`` (and its SecOC variants): every frame on the bus, for every node-ID 1..127;
- :mod:`dbc.layout`, :mod:`dbc.secoc_layout`: the messages and signals the files are made from;
- :mod:`dbc.codec`: encode, decode and check every frame (``FrameChecker``);
- :mod:`dbc.e2e`: CRC-8 and alive counter; :mod:`dbc.secoc`: authenticated frames;
- :mod:`dbc.nmt`: the NMT state machine and frames; :mod:`dbc.syncrule`: the Sync acceptance rule;
- :mod:`dbc.errors`: the exception hierarchy of the whole product; :mod:`dbc.textfile`: bounded
  reading of every input text file.

What it may import: the standard library, python-can, cantools, cryptography, and itself. The
node logic (``bms_node``), the scenario model (``hil_scenarios``) and the simulator
(``bus_sim``) build on it; ``tests/test_layers.py`` holds the rule.

``bess_hil.dbc`` is generated from the layout in :mod:`dbc.layout` by :mod:`dbc.generate`
(``python -m dbc.generate``); edit the layout, not the file.

``BESS_HIL_DBC``: when this environment variable is set (and not empty), :func:`dbc_path`
returns it instead of the installed file, so every command (and the codec,
:func:`dbc.codec.get_codec`) loads that DBC. It must define the same messages and signals
as the installed one (e.g. an edited copy with other comments or cycle times); a file that
does not match what the code expects is refused with one line naming the problem
(:class:`dbc.errors.DbcError`).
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
