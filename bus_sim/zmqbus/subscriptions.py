"""python-can acceptance filters as ZeroMQ prefix subscriptions.

A filter ``{"can_id", "can_mask", "extended"?}`` passes ``id & mask == can_id & mask``. Its
identifiers are enumerated when few enough (at most :data:`MAX_TOPICS_PER_FILTER`, i.e. the
mask leaves at most 8 of the id bits free; an exact-id filter is one topic): each is a 4-byte
prefix subscription (:func:`bus_sim.zmqbus.framing.topic`), so the proxy forwards only them.
A filter without ``extended`` covers standard and extended ids; a mask that leaves more bits
free (e.g. 0x7FF on extended ids) or an inverted filter falls back to one subscription to all
(``b""``). The bus keeps python-can's software filter on top, so the result is exact either way.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any

from .framing import topic

if TYPE_CHECKING:
    from can.typechecking import CanFilter

#: Most identifiers one filter may expand to before it subscribes to everything.
MAX_TOPICS_PER_FILTER = 256
#: python-can's flag of an inverted filter.
CAN_INV_FILTER = 0x2000_0000
ALL = b""
#: CANopen NMT node control (COB-ID 0x000): every node process takes it.
NMT_ID = 0x000


def _ids(can_id: int, mask: int, width: int) -> list[int] | None:
    full = (1 << width) - 1
    if can_id & mask & ~full:
        return []  # the filter wants bits above the width set: no identifier of it matches
    free = [b for b in range(width) if not (mask >> b) & 1]
    if (1 << len(free)) > MAX_TOPICS_PER_FILTER:
        return None
    base = can_id & mask & full
    out = []
    for k in range(1 << len(free)):
        v = base
        for i, b in enumerate(free):
            if (k >> i) & 1:
                v |= 1 << b
        out.append(v)
    return out


def topics(can_filters: Iterable[Mapping[str, Any]] | None) -> set[bytes]:
    """The prefix subscriptions of ``can_filters`` (None or empty: everything, ``{b""}``)."""
    if not can_filters:
        return {ALL}
    out: set[bytes] = set()
    for f in can_filters:
        can_id, mask = int(f["can_id"]), int(f["can_mask"])
        if can_id & CAN_INV_FILTER:
            return {ALL}
        kinds = (f["extended"],) if "extended" in f else (False, True)
        for ext in kinds:
            ids = _ids(can_id, mask, 29 if ext else 11)
            if ids is None:
                return {ALL}
            out.update(topic(i, ext) for i in ids)
    return out


def exact_filters(ids: Iterable[int]) -> list[CanFilter]:
    """python-can filters passing exactly these standard (11-bit) identifiers."""
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(set(ids))]
