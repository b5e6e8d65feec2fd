"""Write a parsed scenario document back as TOML text (the subset scenario files use).

A campaign point is its base scenario's document with some fields changed; the point's text is
what the loader validates (so a bad value gets the scenario's one-line error) and what a bus
run records in its log. ``tomllib.loads(dumps(doc)) == doc`` for tables, arrays of tables,
strings, booleans, integers, floats (``repr``, so every bit survives) and nested arrays.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(key: str) -> str:
    return key if _BARE.match(key) else json.dumps(key)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        # JSON's escapes are TOML basic-string escapes, but JSON writes a character beyond the
        # Basic Multilingual Plane as a surrogate pair (\ud83d\ude00), which TOML rejects: keep
        # such characters literal and escape only what TOML requires (controls, DEL)
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} {v!r} as TOML")


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _table(doc: dict[str, Any], path: list[str], out: list[str]) -> None:
    for k, v in doc.items():
        if not isinstance(v, dict) and not _is_table_array(v):
            out.append(f"{_key(k)} = {_value(v)}")
    for k, v in doc.items():
        sub = [*path, _key(k)]
        if isinstance(v, dict):
            out.append(f"\n[{'.'.join(sub)}]")
            _table(v, sub, out)
        elif _is_table_array(v):
            for item in v:
                out.append(f"\n[[{'.'.join(sub)}]]")
                _table(item, sub, out)


def dumps(doc: dict[str, Any]) -> str:
    """TOML text of ``doc`` (a dict as ``tomllib.loads`` returns it)."""
    out: list[str] = []
    _table(doc, [], out)
    return "\n".join(out).lstrip("\n") + "\n"
