"""bess-hil BESS management node: the node logic (estimators, allocation, W-MSR, the node's
tick and its CAN I/O).

What the package may import, besides itself and the standard library:

* numpy,
* python-can (``can``: the frames and the bus of ``node``, ``group``, ``agent``,
  ``realtime_agent``, ``sync_watch``),
* the protocol layer :mod:`dbc` (the frames the node speaks: codec, E2E, SecOC, NMT, the Sync
  rule; and the exception hierarchy).

Nothing else: not the scenario model (``hil_scenarios``) nor the simulator (``bus_sim``), not
even for type checkers (``if TYPE_CHECKING:``). A scenario reaches the node as any object with
the attributes of :class:`bms_node.node.ScenarioView` (``NodeConfig.from_scenario``), which
:class:`hil_scenarios.model.Scenario` has.

Inside, bottom first: the pure math (``estimators``, ``allocation``, ``graph``, ``wmsr``,
``trigger``, ``config``, ``kernel``, ``lone_code``) imports numpy at most; ``batch`` (one kernel
call for many nodes' steps) and ``lone`` (one node's step in plain floats, bit for bit the
kernel's) the math; ``node`` those, python-can and ``dbc``; ``group``, ``agent``,
``realtime_agent`` and ``sync_watch`` (the agents' Sync watchdog) the node. No module imports
one above it, not even for type checkers (tests/test_node_layers.py).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version(
        "bess-hil"
    )  # the one source: pyproject.toml, through the installed metadata
except PackageNotFoundError:  # pragma: no cover - run from a tree that was never installed
    __version__ = "0+unknown"
