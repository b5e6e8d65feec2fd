"""Which buses receive a frame: acceptance filters evaluated once per identifier and cached.

A route is the tuple of buses (in the order they joined the medium) whose acceptance filters
take a given ``(arbitration_id, extended)`` and whose controller is not bus-off. Buses whose
filters all name one exact identifier (a full mask and an ``extended`` flag, or the full
29-bit mask without one) are indexed by identifier, so building a route costs a dictionary
look-up plus a filter check of the other buses only. Any change of a bus's filters, of the
set of buses or of a bus-off state invalidates the table.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .arbitration import accepts

if TYPE_CHECKING:
    from .bus import SimBus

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
    """Routes of one medium's buses (the list is the medium's own, read live)."""

    __slots__ = ("_buses", "_routes", "_index")

    def __init__(self, buses: list[SimBus]) -> None:
        self._buses = buses
        self._routes: dict[tuple[int, bool], tuple[SimBus, ...]] = {}
        self._index: tuple | None = None

    def invalidate(self) -> None:
        self._routes.clear()
        self._index = None

    def get(self, arbitration_id: int, extended: bool) -> tuple[SimBus, ...]:
        route = self._routes.get((arbitration_id, extended))
        if route is None:
            route = self._routes[(arbitration_id, extended)] = self._build(arbitration_id, extended)
        return route

    def _build(self, arbitration_id: int, extended: bool) -> tuple[SimBus, ...]:
        if self._index is None:
            self._index = self._make_index()
        exact, general, order = self._index
        picked = exact.get((arbitration_id, extended), ())
        more = [b for b in general if accepts(b._filters, arbitration_id, extended)]
        if more:
            picked = sorted({*picked, *more}, key=order.__getitem__)
        return tuple(picked)

    def _make_index(self) -> tuple:
        exact: dict[tuple[int, bool], list[SimBus]] = {}
        general: list[SimBus] = []
        for b in self._buses:
            if b._ctrl.bus_off:
                continue
            keys = exact_keys(b._filters)
            if keys is None:
                general.append(b)
                continue
            for key in keys:
                members = exact.setdefault(key, [])
                if not members or members[-1] is not b:
                    members.append(b)
        return exact, general, {b: k for k, b in enumerate(self._buses)}
