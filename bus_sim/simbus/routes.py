"""Which buses receive a frame: acceptance filters evaluated once per identifier and cached.

A route is the tuple of ports (:class:`~bus_sim.simbus.port.Port`, in the order their buses
joined the medium) whose bus's acceptance filters (python-can's public
:attr:`can.BusABC.filters`) take a given ``(arbitration_id, extended)`` and whose controller
is not bus-off. Buses whose filters all name one exact identifier (a full mask and an
``extended`` flag, or the full 29-bit mask without one) are indexed by identifier, so
building a route costs a dictionary look-up plus a filter check of the other buses only.
Any change of a bus's filters, of the set of buses or of a bus-off state invalidates the
table.
"""

from __future__ import annotations

from .arbitration import accepts
from .port import Port

_STD = 0x7FF
_EXT = 0x1FFFFFFF


def exact_keys(filters) -> list[tuple[int, bool]] | None:
    """(identifier, extended) pairs of filters that each match exactly one identifier per
    format, or None when some filter is wider (or there are none: accept everything)."""
    if not filters:
        return None
    keys = []
    for f in filters:
        ext = f.get("extended")
        can_id, mask = f["can_id"], f["can_mask"]
        if ext is None:  # both formats: exact only with the full 29-bit mask
            if mask & _EXT != _EXT or can_id & ~_EXT:
                return None
            keys.append((can_id, True))
            if can_id <= _STD:
                keys.append((can_id, False))
            continue
        full = _EXT if ext else _STD
        if mask & full != full or can_id & ~full:
            return None
        keys.append((can_id, bool(ext)))
    return keys


class RouteTable:
    """Routes of one medium's ports (the list is the medium's own, read live)."""

    __slots__ = ("_ports", "_routes", "_index")

    def __init__(self, ports: list[Port]) -> None:
        self._ports = ports
        self._routes: dict[tuple[int, bool], tuple[Port, ...]] = {}
        self._index: tuple | None = None

    def invalidate(self) -> None:
        self._routes.clear()
        self._index = None

    def get(self, arbitration_id: int, extended: bool) -> tuple[Port, ...]:
        route = self._routes.get((arbitration_id, extended))
        if route is None:
            route = self._routes[(arbitration_id, extended)] = self._build(arbitration_id, extended)
        return route

    def _build(self, arbitration_id: int, extended: bool) -> tuple[Port, ...]:
        if self._index is None:
            self._index = self._make_index()
        exact, general, order = self._index
        picked = exact.get((arbitration_id, extended), ())
        more = [p for p in general if accepts(p.owner.filters, arbitration_id, extended)]
        if more:
            picked = sorted({*picked, *more}, key=order.__getitem__)
        return tuple(picked)

    def _make_index(self) -> tuple:
        exact: dict[tuple[int, bool], list[Port]] = {}
        general: list[Port] = []
        for p in self._ports:
            if p.ctrl.bus_off:
                continue
            keys = exact_keys(p.owner.filters)
            if keys is None:
                general.append(p)
                continue
            for key in keys:
                members = exact.setdefault(key, [])
                if not members or members[-1] is not p:
                    members.append(p)
        return exact, general, {p: k for k, p in enumerate(self._ports)}
