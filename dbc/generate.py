"""Write ``dbc/bess_hil.dbc`` from the layout in :mod:`dbc.layout` (:data:`dbc.layout.DBC_MESSAGES`:
the CiA 301 NMT command, Sync, every per-node message and the simulator's end of run).

Usage::

    python -m dbc.generate            # rewrite dbc/bess_hil.dbc and the SecOC profiles' DBCs
    python -m dbc.generate PATH       # write the plain DBC elsewhere ('-' for stdout)
    python -m dbc.generate --profile classic [PATH]   # a secured layout (dbc/secoc_layout.py)
    python -m dbc.generate --check    # exit 1 if a shipped file differs from the layout

The text is deterministic (same layout, same bytes). Every per-node message is written for
every node-ID 1..127, so any DBC tool decodes every node's frames without options.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

from dbc.layout import (
    BAUDRATE,
    DBC_MESSAGES,
    E2E_SIGNALS,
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
    "wraps; it numbers the sender's transmission slots of the message. The Heartbeat is the "
    "CiA 301 one: DLC 1, the NMT state, no E2E fields. Nmt (id 0x000) is the CiA 301 NMT "
    "command: DLC 2, command specifier and node-ID (0 = every node), no E2E fields. RunEnd "
    "(id 0x6A0) is the simulator's end of the run, once after its last tick: the last tick "
    "and the reason, no E2E fields; node processes exit on it. The "
    "node's contract (every byte, the order and deadline of a tick's frames, the information "
    "pattern): docs/PROTOCOL.md. "
    "Generated from dbc/layout.py by python -m dbc.generate: edit the layout, not this file."
)
NODE_COMMENTS = {
    "BusSim": "Bus master, NMT master and plant simulator: sends SYNC, the NMT commands, "
    "the measurement frames and the end of the run, receives estimates, commands, diagnostics and heartbeats.",
    "Node": "BESS management node (one per node-ID 1..127): sends estimates, commands, "
    "diagnostics and heartbeats.",
}


#: The frame formats of ``VFrameFormat``: the plain DBC's two, or Vector's list with CAN FD (14).
_FRAME_FORMATS = {
    False: '"StandardCAN","ExtendedCAN"',
    True: '"StandardCAN","ExtendedCAN","reserved","reserved","reserved","reserved","reserved",'
    '"reserved","reserved","reserved","reserved","reserved","reserved","reserved",'
    '"StandardCAN_FD","ExtendedCAN_FD"',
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


def _nodes(m: Message, node_ids: list[int] | None = None) -> Sequence[int | None]:
    if not m.per_node:
        return [None]
    return list(range(NODE_ID_MIN, NODE_ID_MAX + 1)) if node_ids is None else node_ids


def _message_comment(m: Message, n: int | None) -> str:
    if n is None:
        return m.comment
    return f"Node {n}: {m.comment}"


def render(
    node_ids: Iterable[int] | None = None, profile: str | None = None, skip: Iterable[str] = ()
) -> str:
    """The DBC text of the layout: every node-ID 1..127, or only ``node_ids`` (the DBC of one
    scenario, as a run log embeds it); ``profile``: a SecOC profile's secured layout
    (:mod:`dbc.secoc_layout`) instead of the plain one; ``skip``: message kinds left out (a
    run log's DBC leaves out the sensor frames of a run without sensors)."""
    ids = None if node_ids is None else sorted(set(node_ids))
    messages, fd = DBC_MESSAGES, set()
    network_comment = NETWORK_COMMENT
    if profile is not None:
        from dbc import secoc_layout

        messages = secoc_layout.messages(profile)
        fd = {s.kind for s in secoc_layout.secured(profile).values() if s.fd}
        network_comment = secoc_layout.network_comment(profile)
    left_out = set(skip)
    messages = tuple(m for m in messages if m.kind not in left_out)
    out: list[str] = [f'VERSION "{VERSION}"', "", "", "NS_ :"]
    out += [f"\t{s}" for s in _NEW_SYMBOLS]
    out += ["", "BS_:", "", "BU_: BusSim Node", "", ""]
    for m in messages:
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
    out.append(f"CM_ {_quote(network_comment)};")
    for name, text in NODE_COMMENTS.items():
        out.append(f"CM_ BU_ {name} {_quote(text)};")
    for m in messages:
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
        'BA_DEF_ BO_  "VFrameFormat" ENUM  ' + _FRAME_FORMATS[bool(fd)] + ";",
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
    for m in messages:
        for n in _nodes(m, ids):
            fid = m.frame_id(n)
            out.append(f'BA_ "GenMsgCycleTime" BO_ {fid} {m.cycle_ms};')
            out.append(f'BA_ "FunctionCode" BO_ {fid} {m.function_code};')
            if n is not None:
                out.append(f'BA_ "NodeId" BO_ {fid} {n};')
            if m.kind in fd:
                out.append(f'BA_ "VFrameFormat" BO_ {fid} 14;')
    for m in messages:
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


def write(path: str | Path, profile: str | None = None) -> Path:
    """Write the DBC text (of ``profile``, default the plain layout) to ``path``: to a partial
    file beside it, renamed over ``path`` when complete (a full disk never leaves a cut DBC)."""
    import os

    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial")
    try:
        with open(tmp, "w", encoding="utf-8", newline="\n") as f:
            f.write(render(profile=profile))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def shipped() -> dict[str | None, Path]:
    """The shipped DBC files: the plain one (key None) and one per SecOC profile."""
    from dbc import DBC_PATH
    from dbc.secoc_layout import DBC_NAMES

    return {None: DBC_PATH, **{p: DBC_PATH.with_name(n) for p, n in DBC_NAMES.items()}}


def main(argv: list[str] | None = None) -> int:
    from dbc.secoc_layout import PROFILES

    p = argparse.ArgumentParser(prog="python -m dbc.generate", description=__doc__.split("\n")[0])
    p.add_argument(
        "path", nargs="?", help="output file, '-' for stdout (default: every shipped DBC)"
    )
    p.add_argument("--profile", choices=PROFILES, help="a SecOC profile's secured layout")
    p.add_argument("--check", action="store_true", help="exit 1 if a shipped DBC differs")
    args = p.parse_args(argv)
    if args.check:
        stale = [
            path
            for prof, path in shipped().items()
            if path.read_text(encoding="utf-8") != render(profile=prof)
        ]
        for path in stale:
            print(
                f"{path}: differs from dbc/layout.py; run python -m dbc.generate", file=sys.stderr
            )
        return 1 if stale else 0
    if args.path == "-":
        sys.stdout.write(render(profile=args.profile))
        return 0
    if args.path is None and args.profile is None:
        for prof, path in shipped().items():
            print(write(path, prof))
        return 0
    print(write(args.path or shipped()[args.profile], args.profile))
    return 0


if __name__ == "__main__":
    sys.exit(main())
