"""Interfaces that hand a bus its own frames back: refused where the simulator logs its bus.

python-can's ``udp_multicast`` interface delivers every frame a bus sends to that same bus as
well (a multicast socket receives its own datagrams), so the simulator would take its own
``Meas`` and ``Sync`` frames for received ones and log each twice (and ``rerun`` would fail on
the log). Such an interface is refused in one line, before any bus is opened: the row of the
capability table (:mod:`bus_sim.runners.capabilities`) for the interface class
``udp_multicast``, which every run consults; :func:`refuse_echoing` asks that row alone.
"""

from __future__ import annotations

from bus_sim.runners.capabilities import ECHOING_INTERFACES, interface_class, refusal
from dbc.errors import BusError

__all__ = ["ECHOING_INTERFACES", "refuse_echoing"]

#: The names callers gave the mode before the capability table had its keys.
_LEGACY = {"bess-hil run": "lockstep", "--processes": "processes", "bess-hil sim": "sim"}


def refuse_echoing(interface: str | None, mode: str = "lockstep") -> None:
    """Raise :class:`BusError` (one line) for an interface of :data:`ECHOING_INTERFACES` in
    ``mode`` (a key of :data:`bus_sim.runners.capabilities.MODES`)."""
    if interface_class(interface) != "udp_multicast":
        return
    line = refusal(_LEGACY.get(mode, mode), interface)
    if line is not None:
        raise BusError(line)
