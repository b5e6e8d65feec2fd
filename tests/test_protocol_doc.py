"""docs/PROTOCOL.md, the node's contract, describes every frame the DBC files define.

For the plain DBC (``dbc/bess_hil.dbc``) every message kind has a section (a heading
``### `Kind` ...``) with one table row per signal, at the DBC's bytes, bits, scale, offset,
range and unit, and one row per value of every value table (the NMT commands, the NMT states,
the modes); for each SecOC profile's DBC the section ``### Profile `<name>` ...`` has one row
per (message, signal). A row for a signal the DBC does not have fails too, so the document
cannot drift from dbc/layout.py. The check is :func:`missing`; a test removes one row and sees
it reported.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import cantools
import pytest

from dbc import DBC_PATH
from dbc.nmt import NmtCommand
from dbc.secoc_layout import DBC_NAMES

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "PROTOCOL.md"
HEADING = re.compile(r"^(#{1,6}) (.*)$")


def _db(path: Path):
    return cantools.database.load_file(str(path), strict=True)


@pytest.fixture(scope="module")
def dbs() -> dict[str | None, object]:
    """The plain DBC (key None) and each SecOC profile's."""
    out = {None: _db(DBC_PATH)}
    for profile, name in DBC_NAMES.items():
        out[profile] = _db(DBC_PATH.with_name(name))
    return out


def _kind(message_name: str) -> str:
    """``Est_3`` -> ``Est``; ``Sync`` and ``Nmt`` stay."""
    head, _, tail = message_name.rpartition("_")
    return head if head and tail.isdigit() else message_name


def _one_per_kind(db) -> dict[str, object]:
    """One message of each kind (node 1's; the others have node 1's signals, test_dbc_file)."""
    out: dict[str, object] = {}
    for m in sorted(db.messages, key=lambda m: m.frame_id):
        out.setdefault(_kind(m.name), m)
    return out


def sections(text: str) -> dict[object, list[list[str]]]:
    """Table rows (cells) per section: ``"Kind"`` for ``### `Kind` ...``, ``("profile", p)``
    for ``### Profile `p` ...``; a section ends at the next heading of level 3 or above."""
    out: dict[object, list[list[str]]] = {}
    key: object = None
    for line in text.splitlines():
        m = HEADING.match(line)
        if m:
            key = None
            if len(m.group(1)) == 3:
                title = m.group(2)
                if (p := re.match(r"Profile `(\w+)`", title)) is not None:
                    key = ("profile", p.group(1))
                elif (k := re.match(r"`(\w+)`", title)) is not None:
                    key = k.group(1)
            if key is not None:
                out.setdefault(key, [])
            continue
        if key is not None and line.startswith("|"):
            out[key].append(_cells(line))
    return out


def _cells(line: str) -> list[str]:
    return [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]


def _g(x: float) -> str:
    """A number as the document writes it (large all-ones maxima as 2^n - 1)."""
    if abs(x) >= 1e6:  # cantools may hold 2^64 - 1 as a float
        n = round(math.log2(float(x) + 1))
        assert math.isclose(float(x), 2**n - 1, rel_tol=1e-12), x
        return f"2^{n} - 1"
    return f"{float(x):g}"


def _expected(s) -> list[str]:
    """bytes, bits, scale/offset, range, unit cells of signal ``s``."""
    b0, b1 = s.start // 8, (s.start + s.length - 1) // 8
    rng = f"{_g(s.minimum)} .. {_g(s.maximum)}"
    if (s.choices or {}).get((1 << s.length) - 1) == "SNA":
        rng += f"; SNA {(1 << s.length) - 1}"
    return [
        f"{b0}" if b0 == b1 else f"{b0}..{b1}",
        f"{s.start}\\|{s.length}",
        f"{_g(s.scale)}, {_g(s.offset)}",
        rng,
        s.unit or "-",
    ]


def _value_rows(rows: list[list[str]]) -> set[tuple[int, str]]:
    out = set()
    for c in rows:
        if len(c) >= 2 and re.fullmatch(r"0x[0-9A-Fa-f]+|\d+", c[0]) and c[1].startswith("`"):
            out.add((int(c[0], 0), c[1].strip("`")))
    return out


def missing(text: str, dbs: dict) -> list[str]:
    """What ``text`` fails to describe (or describes wrongly) of the DBC files ``dbs``."""
    found = sections(text)
    problems: list[str] = []
    for kind, msg in _one_per_kind(dbs[None]).items():
        rows = found.get(kind)
        if rows is None:
            problems.append(f"{kind}: no section '### `{kind}` ...'")
            continue
        by_signal = {c[0].strip("`"): c for c in rows if len(c) >= 6 and c[0].startswith("`")}
        names = {s.name for s in msg.signals}
        for s in msg.signals:
            row = by_signal.get(s.name)
            if row is None:
                problems.append(f"{kind}.{s.name}: no row")
            elif row[1:6] != _expected(s):
                problems.append(f"{kind}.{s.name}: row {row[1:6]} != DBC {_expected(s)}")
            for raw, label in (s.choices or {}).items():
                if str(label) != "SNA" and (int(raw), str(label)) not in _value_rows(rows):
                    problems.append(f"{kind}.{s.name}: no row for value {raw} `{label}`")
        for name, row in by_signal.items():
            if name not in names and re.fullmatch(r"\d+\\\|\d+", row[2]):
                problems.append(f"{kind}.{name}: row for a signal the DBC does not have")
    for profile in (p for p in dbs if p is not None):
        rows = found.get(("profile", profile))
        if rows is None:
            problems.append(f"profile {profile}: no section '### Profile `{profile}` ...'")
            continue
        by_pair = {
            (c[0].strip("`"), c[1].strip("`")): c
            for c in rows
            if len(c) >= 7 and c[0].startswith("`")
        }
        pairs = set()
        for kind, msg in _one_per_kind(dbs[profile]).items():
            for s in msg.signals:
                pairs.add((kind, s.name))
                row = by_pair.get((kind, s.name))
                if row is None:
                    problems.append(f"{profile} {kind}.{s.name}: no row")
                elif row[2:7] != _expected(s):
                    problems.append(
                        f"{profile} {kind}.{s.name}: row {row[2:7]} != DBC {_expected(s)}"
                    )
        for pair in sorted(set(by_pair) - pairs):
            problems.append(f"{profile} {pair[0]}.{pair[1]}: row for a signal the DBC lacks")
    return problems


def test_every_signal_and_value_of_every_dbc_is_in_the_document(dbs):
    assert missing(DOC.read_text(encoding="utf-8"), dbs) == []


def test_every_nmt_command_is_described(dbs):
    """The NMT section lists each command the node obeys (dbc/nmt.py), as the DBC names it."""
    rows = sections(DOC.read_text(encoding="utf-8"))["Nmt"]
    listed = {raw for raw, _ in _value_rows(rows)}
    assert {int(c) for c in NmtCommand} <= listed
    table = dbs[None].get_message_by_frame_id(0x000).get_signal_by_name("Command").choices
    assert {int(k) for k in table} == {int(c) for c in NmtCommand}


def test_removing_one_signal_row_is_reported(dbs):
    text = DOC.read_text(encoding="utf-8")
    lines = text.splitlines(keepends=True)
    at = next(i for i, line in enumerate(lines) if line.startswith("| `SocEstimate` |"))
    cut = "".join(lines[:at] + lines[at + 1 :])
    assert missing(cut, dbs) == ["Est.SocEstimate: no row"]
    # a wrong bit position, a wrong unit, a dropped NMT command, a dropped profile row
    assert missing(text.replace("| `Load` | 4..6 | 33\\|20", "| `Load` | 4..6 | 32\\|20", 1), dbs)
    wrong_unit = "| 1e-05, -5 | -5 .. 5.48574; SNA 1048575 | 1 | Ehat_i"
    assert wrong_unit in text
    assert missing(text.replace(wrong_unit, wrong_unit.replace("| 1 |", "| 1/h |")), dbs) == [
        "Est.SocEstimate: row ['4..6', '36\\\\|20', '1e-05, -5', '-5 .. 5.48574; SNA 1048575', "
        "'1/h'] != DBC ['4..6', '36\\\\|20', '1e-05, -5', '-5 .. 5.48574; SNA 1048575', '1']"
    ]
    assert missing(text.replace("| 0x81 | `ResetNode` |", "| 0x81 | reset |"), dbs) == [
        "Nmt.Command: no row for value 129 `ResetNode`"
    ]
    fd_row = "| `Diag` | `MacHi` | 16..23 |"
    assert text.count(fd_row) == 1
    cut = "".join(line for line in lines if not line.startswith(fd_row))
    assert missing(cut, dbs) == ["fd Diag.MacHi: no row"]


def test_the_documented_crc_example_is_what_the_codec_sends():
    from dbc import e2e
    from dbc.codec import get_codec

    text = DOC.read_text(encoding="utf-8")
    msg = get_codec().encode("Est", 3, {"PowerEstimate": 0.06, "SocEstimate": 0.5}, counter=7)
    assert f"`183#{bytes(msg.data).hex().upper()}`" in text
    assert e2e.crc8(b"123456789") == 0x4B and "0x4B" in text
    assert e2e.crc8(bytes([0x83, 0x01]) + bytes(msg.data[1:])) == msg.data[0] == 0x5F
    assert "**0x5F**" in text
