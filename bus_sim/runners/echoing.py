"""Interfaces that hand a bus its own frames back: refused where the simulator logs its bus.

python-can's ``udp_multicast`` interface delivers every frame a bus sends to that same bus as
well (a multicast socket receives its own datagrams), so the simulator would take its own
``Meas`` and ``Sync`` frames for received ones and log each twice (and ``rerun`` would fail on
the log). Such an interface is refused in one line, before any bus is opened.
"""

from __future__ import annotations

from dbc.errors import BusError

#: python-can interfaces whose buses receive their own frames.
ECHOING_INTERFACES = frozenset({"udp_multicast"})


def refuse_echoing(interface: str | None, where: str) -> None:
    """Raise :class:`BusError` (one line) for an interface of :data:`ECHOING_INTERFACES`."""
    if interface in ECHOING_INTERFACES:
        raise BusError(
            f"-i {interface} with {where}: that interface hands a bus its own frames back, so "
            "every Meas and Sync would be logged twice; use -i remote (one host), socketcan or "
            "another interface"
        )
