"""Write ``dbc/bess_hil.dbc`` from the layout in :mod:`dbc.layout`.

Usage::

    python -m dbc.generate            # rewrite the installed dbc/bess_hil.dbc
    python -m dbc.generate PATH       # write it elsewhere ('-' for stdout)
    python -m dbc.generate --check    # exit 1 if the shipped file differs from the layout

The text is deterministic (same layout, same bytes). Every per-node message is written for
every node-ID 1..127, so any DBC tool decodes every node's frames without options.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable
from pathlib import Path

from dbc.layout import (
    BAUDRATE,
    E2E_SIGNALS,
    MESSAGES,
    NODE_ID_MAX,
    NODE_ID_MIN,
    Message,
    Signal,
)

VERSION = "bess-hil 2"

_NEW_SYMBOLS = (
    "NS_DESC_ CM_ BA_DEF_ BA_ VAL_ CAT_DEF_ CAT_ FILTER BA_DEF_DEF_ EV_DATA_ ENVVAR_DATA_ "
    "SGTYPE_ SGTYPE_VAL_ BA_DEF_SGTYPE_ BA_SGTYPE_ SIG_TYPE_REF_ VAL_TABLE_ SIG_GROUP_ "
    "SIG_VALTYPE_ SIGTYPE_VALTYPE_ BO_TX_BU_ BA_DEF_REL_ BA_REL_ BA_DEF_DEF_REL_ BU_SG_REL_ "
    "BU_EV_REL_ BU_BO_REL_ SG_MUL_VAL_"
).split()

NETWORK_COMMENT = (
    "bess-hil: frames of the distributed BESS management nodes. CANopen identifiers: COB-ID "
    "= function code + node-ID, node-ID 1..127. Every per-node message is defined for every "
    "node-ID as a message of its own, named <kind>_<n> (Est_3 = node 3's Est, id 0x183); "
    "the message attributes FunctionCode and NodeId hold the two parts, frame id = "
    "FunctionCode + NodeId. Byte order Intel (little-endian), classic CAN; unused bits are "
    "sent as 0. An all-ones raw value (value description SNA) means signal not available. "
    "End-to-end protection of Est, Meas, Cmd and Diag, in the manner of AUTOSAR E2E profile "
    "1/2: Crc (byte 0) is CRC-8 SAE J1850 (polynomial 0x1D, initial value 0xFF, final XOR "
    "0xFF) over the 16-bit data ID, which is the frame id as two bytes little-endian, "
    "followed by payload bytes 1..7; AliveCounter (low nibble of byte 1) counts 0..15 and "
    "wraps. The Heartbeat is the CiA 301 one: DLC 1, the NMT state, no E2E fields. "
    "Generated from dbc/layout.py by python -m dbc.generate: edit the layout, not this file."
)
NODE_COMMENTS = {
    "BusSim": "Bus master and plant simulator: sends SYNC and the measurement frames, "
    "receives commands, diagnostics and heartbeats.",
    "Node": "BESS management node (one per node-ID 1..127): sends estimates, commands, "
    "diagnostics and heartbeats.",
}


def _num(x: float) -> str:
    """A number as the DBC writes it: integers plain, others in shortest round-trip form."""
    if float(x).is_integer():
        return str(int(x))
    return repr(float(x))


def _quote(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _all_signals(m: Message) -> list[Signal]:
    sigs = [*E2E_SIGNALS, *m.signals] if m.e2e else list(m.signals)
    return sorted(sigs, key=lambda s: s.start)


def _nodes(m: Message, node_ids: list[int] | None = None) -> list[int | None]:
    if not m.per_node:
        return [None]
    return list(range(NODE_ID_MIN, NODE_ID_MAX + 1)) if node_ids is None else node_ids


def _message_comment(m: Message, n: int | None) -> str:
    if n is None:
        return m.comment
    return f"Node {n}: {m.comment}"


def render(node_ids: Iterable[int] | None = None) -> str:
    """The DBC text of the layout: every node-ID 1..127, or only ``node_ids`` (the DBC of one
    scenario, as a run log embeds it)."""
    ids = None if node_ids is None else sorted(set(node_ids))
    out: list[str] = [f'VERSION "{VERSION}"', "", "", "NS_ :"]
    out += [f"\t{s}" for s in _NEW_SYMBOLS]
    out += ["", "BS_:", "", "BU_: BusSim Node", "", ""]
    for m in MESSAGES:
        for n in _nodes(m, ids):
            out.append(f"BO_ {m.frame_id(n)} {m.name(n)}: {m.length} {m.sender}")
            for s in _all_signals(m):
                receivers = ",".join(m.receivers)
                out.append(
                    f" SG_ {s.name} : {s.start}|{s.length}@1+ ({_num(s.scale)},{_num(s.offset)}) "
                    f"[{_num(s.minimum)}|{_num(s.maximum)}] {_quote(s.unit)} {receivers}"
                )
            out.append("")
    out.append("")
    out.append(f"CM_ {_quote(NETWORK_COMMENT)};")
    for name, text in NODE_COMMENTS.items():
        out.append(f"CM_ BU_ {name} {_quote(text)};")
    for m in MESSAGES:
        for n in _nodes(m, ids):
            fid = m.frame_id(n)
            out.append(f"CM_ BO_ {fid} {_quote(_message_comment(m, n))};")
            for s in _all_signals(m):
                out.append(f"CM_ SG_ {fid} {s.name} {_quote(s.comment)};")
    out += [
        'BA_DEF_  "BusType" STRING ;',
        'BA_DEF_  "Baudrate" INT 10000 1000000;',
        'BA_DEF_ BO_  "GenMsgCycleTime" INT 0 65535;',
        'BA_DEF_ BO_  "GenMsgSendType" ENUM  "Cyclic","NotUsed","IfActive","NoMsgSendType";',
        'BA_DEF_ BO_  "VFrameFormat" ENUM  "StandardCAN","ExtendedCAN";',
        'BA_DEF_ BO_  "FunctionCode" HEX 0 2047;',
        f'BA_DEF_ BO_  "NodeId" INT 0 {NODE_ID_MAX};',
        'BA_DEF_DEF_  "BusType" "CAN";',
        f'BA_DEF_DEF_  "Baudrate" {BAUDRATE};',
        'BA_DEF_DEF_  "GenMsgCycleTime" 0;',
        'BA_DEF_DEF_  "GenMsgSendType" "Cyclic";',
        'BA_DEF_DEF_  "VFrameFormat" "StandardCAN";',
        'BA_DEF_DEF_  "FunctionCode" 0;',
        'BA_DEF_DEF_  "NodeId" 0;',
        'BA_ "BusType" "CAN";',
        f'BA_ "Baudrate" {BAUDRATE};',
    ]
    for m in MESSAGES:
        for n in _nodes(m, ids):
            fid = m.frame_id(n)
            out.append(f'BA_ "GenMsgCycleTime" BO_ {fid} {m.cycle_ms};')
            out.append(f'BA_ "FunctionCode" BO_ {fid} {m.function_code};')
            if n is not None:
                out.append(f'BA_ "NodeId" BO_ {fid} {n};')
    for m in MESSAGES:
        for n in _nodes(m, ids):
            fid = m.frame_id(n)
            for s in _all_signals(m):
                table = dict(s.choices or {})
                if s.sna:
                    table[(1 << s.length) - 1] = "SNA"
                if table:
                    entries = " ".join(f"{raw} {_quote(label)}" for raw, label in table.items())
                    out.append(f"VAL_ {fid} {s.name} {entries} ;")
    out.append("")
    return "\n".join(out)


def write(path: str | Path) -> Path:
    """Write the DBC text to ``path``; returns the path."""
    path = Path(path)
    path.write_text(render(), encoding="utf-8", newline="\n")
    return path


def main(argv: list[str] | None = None) -> int:
    from dbc import DBC_PATH

    p = argparse.ArgumentParser(prog="python -m dbc.generate", description=__doc__.split("\n")[0])
    p.add_argument("path", nargs="?", help=f"output file, '-' for stdout (default {DBC_PATH})")
    p.add_argument("--check", action="store_true", help="exit 1 if the shipped DBC differs")
    args = p.parse_args(argv)
    if args.check:
        same = DBC_PATH.read_text(encoding="utf-8") == render()
        if not same:
            print(
                f"{DBC_PATH}: differs from dbc/layout.py; run python -m dbc.generate",
                file=sys.stderr,
            )
        return 0 if same else 1
    if args.path == "-":
        sys.stdout.write(render())
        return 0
    print(write(args.path or DBC_PATH))
    return 0


if __name__ == "__main__":
    sys.exit(main())
