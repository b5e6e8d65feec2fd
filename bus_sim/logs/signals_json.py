"""The JSON text of one ``/signals`` record, fast: :func:`signals_json`.

A record is ``{"tick": <int>, "counter": <int or null>, <signal>: <number or null>, ...}`` in
the order of the decoded signals (:mod:`bus_sim.logs.runlog`). Written with a per-layout template,
it is byte for byte what the generic compact encoder (:func:`bus_sim.mcaplog.codec.dumps`)
gives for the same dict: ``int`` and ``float`` as their ``repr`` (which is what ``json``
writes), ``None`` as ``null``. Any other value (a non-finite float, a bool, a numpy scalar)
takes the generic encoder, as does a signal named ``tick`` or ``counter``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

from bus_sim.mcaplog.codec import dumps

_TEMPLATES: dict[tuple[str, ...], str | None] = {}


def _template(names: tuple[str, ...]) -> str | None:
    if "tick" in names or "counter" in names:
        return None  # the dict would overwrite them in place: leave it to the encoder
    fields = ("tick", "counter", *names)
    return "{" + ",".join(json.dumps(name).replace("%", "%%") + ":%s" for name in fields) + "}"


def signals_json(tick: int, counter: int | None, signals: Mapping[str, Any]) -> bytes:
    """Compact JSON of ``{"tick": tick, "counter": counter, **signals}``."""
    names = tuple(signals)
    template = _TEMPLATES.get(names, "")
    if template == "":
        template = _TEMPLATES[names] = _template(names)
    values: tuple[Any, ...] = (tick, counter, *signals.values())  # checked one by one below
    if template is not None:
        texts = []
        for value in values:
            kind = type(value)
            if kind is float and value - value == 0.0:  # finite
                texts.append(float.__repr__(value))
            elif kind is int:
                texts.append(int.__repr__(value))
            elif value is None:
                texts.append("null")
            else:
                break
        else:
            return (template % tuple(texts)).encode()
    record = {"tick": tick, "counter": counter}
    record.update(signals)
    return dumps(record)


__all__ = ["signals_json"]
