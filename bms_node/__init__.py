"""bess-hil BESS management node: the node logic (estimators, allocation, W-MSR, the node's
tick and its CAN I/O).

The pure math (``estimators``, ``allocation``, ``graph``, ``kernel``) imports only numpy. The
frames it speaks (codec, E2E, SecOC, NMT, the Sync rule) are the protocol layer :mod:`dbc`;
the node imports that layer and never the scenario model or the simulator.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("bess-hil")  # the one source: pyproject.toml, through the installed metadata
except PackageNotFoundError:  # pragma: no cover - run from a tree that was never installed
    __version__ = "0+unknown"
