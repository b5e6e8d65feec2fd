"""The one codec of every frame on the bus: the layout of ``dbc/bess_hil.dbc``, with node-IDs.

Identifiers (CANopen, CiA 301): ``Sync`` has the fixed id 0x080; every per-node message has a
function code (``Est`` 0x180, ``Meas`` 0x200, ``Cmd`` 0x280, ``Diag`` 0x380, ``Heartbeat``
0x700) and node n (1..127) sends or receives it as frame id function code + n. The DBC
defines every one of these as a message of its own (``Est_3`` at 0x183; attributes
``FunctionCode`` and ``NodeId``), generated from :mod:`dbc.layout`; this codec maps every
frame id to its kind and node-ID (and back) and uses one encode/decode plan per kind.

Use::

    codec = get_codec()                      # built once per process
    msg = codec.encode("Est", 3, {"PowerEstimate": 0.06, "SocEstimate": 0.5}, counter=7)
    d = codec.decode(msg)                    # Decoded(kind="Est", node_id=3, signals={...}, ...)
    rx = codec.checker()                     # stateful: also checks the alive counter
    d = rx.receive(msg)                      # Decoded, or None (dropped and counted in rx.drops)

Values are physical (units in the DBC). ``None`` encodes the all-ones raw value "signal not
available" (SNA) where the DBC declares one (value description ``SNA``), and decodes back to
``None``. Values outside a signal's DBC range are refused with :class:`EncodeError` naming
the message, node, signal, value and the allowed range; nothing is ever clipped. Signals
with a value table (``Mode``, ``NodeState``) take the table's numbers (or the
:class:`Mode` / :class:`NodeState` members, or their names) and decode to plain ints.

The E2E fields (``Crc``, ``AliveCounter``; see :mod:`dbc.e2e`) of Est, Meas, Cmd and
Diag are not part of the signal dict: :meth:`Codec.encode` takes the counter (any int, used
modulo 16) and computes the CRC; :meth:`Codec.decode` verifies length and CRC and returns the
counter. ``Sync`` and the CiA 301 ``Heartbeat`` (DLC 1: the NMT state) carry neither; their
counter is ``None``.

Which DBC: the installed one is built straight from :mod:`dbc.layout` when the file is the
text the generator writes (no DBC parse at start-up); any other file (``BESS_HIL_DBC``) is
loaded with cantools and checked against the layout: every message of every node-ID present,
at its id, with its attributes and the same signals as node 1's (whose scaling the codec
then uses), or :class:`DbcError` names the first problem.

Speed: encoding and decoding work on one Python int with precomputed shifts and masks (all
signals are unsigned Intel byte order, so the frame is ``int.to_bytes(length, "little")``).
``tests/test_codec.py`` checks that the bytes equal cantools' own ``Message.encode`` for every
message. Physical values are computed as ``(raw - offset/scale) / (1/scale)``, so a value on
the signal's grid (e.g. 0.06) decodes to exactly the same float that was encoded.
"""

from __future__ import annotations

import enum
import functools
import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, NoReturn, Protocol

import can

from dbc import e2e, layout, textfile
from dbc.errors import DbcError, DecodeError, EncodeError
from dbc.syncrule import SYNC_AHEAD, SYNC_BEHIND, SYNC_PERIOD, SYNC_REPEATED, SyncRule

#: Message kinds, in the order of their identifiers.
KINDS: tuple[str, ...] = layout.KINDS
#: Kinds that carry a node-ID in their identifier.
NODE_KINDS: tuple[str, ...] = tuple(m.kind for m in layout.MESSAGES if m.per_node)
#: Kinds that carry the E2E fields (Crc, AliveCounter).
E2E_KINDS: tuple[str, ...] = tuple(m.kind for m in layout.MESSAGES if m.e2e)
SYNC_ID = layout.SYNC_ID
FUNCTION_CODES: dict[str, int] = {m.kind: m.function_code for m in layout.MESSAGES if m.per_node}
NODE_ID_MIN = layout.NODE_ID_MIN
NODE_ID_MAX = layout.NODE_ID_MAX
E2E_SIGNALS = tuple(s.name for s in layout.E2E_SIGNALS)

#: Payload signals of each message, fixed: other code uses these names.
SIGNALS: dict[str, tuple[str, ...]] = {
    m.kind: tuple(s.name for s in m.signals) for m in layout.MESSAGES
}


class DropReason(str, enum.Enum):
    """Why a received frame was dropped: the ``kind`` of :class:`DecodeError`, countable."""

    UNKNOWN_ID = "unknown_id"  # not an id of ours (or extended / remote / error / FD frame)
    WRONG_LENGTH = "wrong_length"  # data length is not the message's (8; Heartbeat 1)
    BAD_CRC = "bad_crc"  # E2E CRC mismatch
    REPEATED_COUNTER = "repeated_counter"  # same alive counter as the last accepted frame
    STALE_COUNTER = "stale_counter"  # counter jumped by more than max_delta (mod 16)
    BAD_VALUE = "bad_value"  # a raw value outside its value table (a byte that is no NMT state)
    # Sync frames the sequence rule drops (dbc/syncrule.py)
    SYNC_PERIOD = SYNC_PERIOD  # a period other than the scenario's
    SYNC_REPEATED = SYNC_REPEATED  # the tick of the last accepted Sync again
    SYNC_BEHIND = SYNC_BEHIND  # a tick behind the last accepted one
    SYNC_AHEAD = SYNC_AHEAD  # a jump ahead not (yet) confirmed by the next Sync
    UNKNOWN_NODE = "unknown_node"  # a valid frame of a node-ID that is not in the scenario

    def __str__(self) -> str:
        return self.value


class Mode(enum.IntEnum):
    """Value table of ``Cmd.Mode``."""

    Idle = 0
    Discharge = 1
    Charge = 2
    Fault = 3


class NodeState(enum.IntEnum):
    """Value table of ``Heartbeat.NodeState`` (CANopen NMT states, CiA 301)."""

    BootUp = 0
    Stopped = 4
    Operational = 5
    PreOperational = 127


_ENUMS: dict[str, type[enum.IntEnum]] = {"Mode": Mode, "NodeState": NodeState}


class Decoded(NamedTuple):
    """A decoded frame: physical signal values (``None`` = SNA), alive counter, frame id."""

    kind: str
    node_id: int | None  # None for Sync
    signals: dict[str, Any]
    counter: int | None  # None for Sync
    frame_id: int


@dataclass(frozen=True)
class SignalSpec:
    """One payload signal, as the DBC defines it."""

    name: str
    start: int  # Intel start bit (LSB)
    length: int
    scale: float
    offset: float
    minimum: float
    maximum: float
    unit: str
    choices: dict[int, str] | None  # value table without the SNA entry
    sna: int | None  # raw all-ones "not available" value, if the signal has one
    comment: str
    raw_min: int
    raw_max: int

    @property
    def is_integer(self) -> bool:
        return self.scale == 1 and self.offset == 0


@dataclass(frozen=True)
class MessageSpec:
    """One message of the DBC and its identifier mapping."""

    kind: str
    dbc_frame_id: int  # the id of Sync; node 1's id for per-node messages
    function_code: int | None  # None: fixed id (Sync)
    length: int
    cycle_time_ms: int | None
    senders: tuple[str, ...]
    comment: str
    signals: tuple[SignalSpec, ...]  # payload signals (no E2E fields), in DBC bit order
    e2e: bool

    def frame_id(self, node_id: int | None) -> int:
        if self.function_code is None:
            return self.dbc_frame_id
        assert node_id is not None
        return self.function_code + node_id


# Per-signal encode/decode plan: (name, shift, mask, mode, a, b, lo, hi, sna, choices)
# mode 0: integer raw = value; mode 1: scaled, raw = round(value * a) - b;
# decode: integer -> raw; scaled -> (raw + b) / a.
_INT = 0
_SCALED = 1


class _Plan(NamedTuple):
    spec: MessageSpec
    fields: tuple[tuple, ...]
    names: frozenset[str]
    n: int
    length: int  # data bytes


class Codec:
    """Node-ID-aware encoder/decoder of the bess-hil frames. Build it once: :func:`get_codec`."""

    def __init__(self, path: str | Path | None = None) -> None:
        if path is None:
            from dbc import dbc_path

            path = dbc_path()
        self.path = Path(path)
        shown = textfile.shown(self.path)
        try:
            # a regular file of at most LIMITS["DBC"] bytes (not /dev/zero, not a FIFO), read
            # once: the cantools parse below reads these bytes, not the file again
            raw_text = textfile.read_bytes(self.path, "DBC")
        except textfile.InputFileError as exc:
            cause = exc.__cause__ or exc  # the OSError, when there is one
            if exc.reason == "no such file":
                raise DbcError(f"{shown}: DBC file not found") from cause
            raise DbcError(f"{shown}: cannot read DBC file: {exc.reason}") from cause
        self._raw = raw_text
        self._db = None
        #: True when the file is the generator's own text (``python -m dbc.generate``)
        self.generated = raw_text == _generated_dbc()
        if self.generated:
            # the generator's own text: the layout is the DBC, no need to parse it
            self.messages: dict[str, MessageSpec] = {
                m.kind: _spec_from_layout(m) for m in layout.MESSAGES
            }
        else:
            self._db = self._load()
            self.messages = {
                kind: self._read_kind(kind)
                for kind in KINDS
                if kind not in layout.SENSOR_KINDS or self._has(kind)
            }
        self._plans: dict[str, _Plan] = {k: _make_plan(s) for k, s in self.messages.items()}
        # frame id -> (kind, node_id, plan, crc register after the data ID)
        self._rx: dict[int, tuple[str, int | None, _Plan, int]] = {}
        self._tx: dict[tuple[str, int | None], tuple[int, int]] = {}
        for kind, plan in self._plans.items():
            spec = plan.spec
            nodes = (None,) if spec.function_code is None else range(NODE_ID_MIN, NODE_ID_MAX + 1)
            for node in nodes:
                fid = spec.frame_id(node)
                if fid in self._rx:
                    raise DbcError(f"{self.path}: frame id 0x{fid:03X} used twice")
                reg = e2e.data_id_register(fid) if spec.e2e else 0
                self._rx[fid] = (kind, node, plan, reg)
                self._tx[(kind, node)] = (fid, reg)

    @property
    def db(self):
        """The DBC as a ``cantools.database.Database`` (parsed on first use)."""
        if self._db is None:
            self._db = self._load()
        return self._db

    # ------------------------------------------------------------------ building
    def _load(self):
        """Parse the bytes read in ``__init__`` as ``cantools.database.load_file`` would the
        file: the format from the suffix (``.dbc``), cp1252 text with undecodable bytes
        replaced (a UTF-8 byte-order mark: UTF-8 text), strict."""
        import cantools.database

        shown = textfile.shown(self.path)
        fmt = self.path.suffix[1:].lower()
        try:
            text = textfile.decode(
                self._raw, self.path, "cp1252" if fmt in ("dbc", "sym") else "utf-8", "replace"
            )
        except textfile.InputFileError as exc:
            raise DbcError(f"{shown}: not a loadable DBC file: {exc.reason}") from exc
        try:
            return cantools.database.load_string(text, database_format=fmt, strict=True)
        except Exception as exc:  # cantools raises parse/format errors of several types
            # cantools' messages may span lines and quote the file's bytes: one printable line
            reason = textfile.printable(str(exc), 300)
            raise DbcError(f"{shown}: not a loadable DBC file: {reason}") from exc

    def _has(self, kind: str) -> bool:
        """The DBC defines ``kind`` (node 1's message): a DBC without the sensor frames
        (:data:`dbc.layout.SENSOR_KINDS`) loads, for runs without sensors."""
        try:
            self.db.get_message_by_name(layout.BY_KIND[kind].name(NODE_ID_MIN))
        except KeyError:
            return False
        return True

    def _read_kind(self, kind: str) -> MessageSpec:
        """Check every message of ``kind`` (each node-ID's) against the layout; node 1's spec."""
        lay = layout.BY_KIND[kind]
        nodes = range(NODE_ID_MIN, NODE_ID_MAX + 1) if lay.per_node else (None,)
        spec: MessageSpec | None = None
        first: tuple[str, tuple] | None = None
        for node in nodes:
            name = lay.name(node)
            where = f"{self.path}: message {name}"
            try:
                msg = self.db.get_message_by_name(name)
            except KeyError as exc:
                raise DbcError(f"{where}: missing") from exc
            fid = lay.frame_id(node)
            if msg.frame_id != fid or msg.is_extended_frame:
                raise DbcError(f"{where}: must have the standard id 0x{fid:03X}")
            if msg.is_fd or msg.length != lay.length:
                raise DbcError(f"{where}: must be a classic CAN frame of {lay.length} data bytes")
            attrs = msg.dbc.attributes if msg.dbc is not None else {}
            code = int(attrs["FunctionCode"].value) if "FunctionCode" in attrs else 0
            nid = int(attrs["NodeId"].value) if "NodeId" in attrs else 0
            if (code, nid) != (lay.function_code, node or 0):
                raise DbcError(
                    f"{where}: attributes FunctionCode 0x{lay.function_code:03X} and NodeId "
                    f"{node or 0} expected (got 0x{code:03X} and {nid})"
                )
            shape = _signal_shape(msg)
            if first is None:
                spec = _read_message(kind, msg, where, lay)
                first = (name, shape)
            elif shape != first[1]:
                raise DbcError(f"{where}: signals differ from those of {first[0]}")
        assert spec is not None
        return spec

    # ------------------------------------------------------------------ ids
    def frame_id(self, kind: str, node_id: int | None = None) -> int:
        """Frame id of message ``kind`` for ``node_id`` (``None`` for Sync)."""
        try:
            return self._tx[(kind, node_id)][0]
        except (KeyError, TypeError):
            raise EncodeError(None, _bad_target(kind, node_id)) from None

    def parse_id(self, frame_id: int) -> tuple[str, int | None] | None:
        """``(kind, node_id)`` of a frame id, or ``None`` if the id is not ours."""
        entry = self._rx.get(frame_id)
        return None if entry is None else (entry[0], entry[1])

    # ------------------------------------------------------------------ encode
    def encode_data(
        self, kind: str, node_id: int | None, signals: Mapping[str, Any], counter: int = 0
    ) -> tuple[int, bytearray]:
        """``(frame_id, data)`` of a frame; see :meth:`encode`."""
        try:
            fid, reg = self._tx[(kind, node_id)]
        except (KeyError, TypeError):
            raise EncodeError(None, _bad_target(kind, node_id)) from None
        plan = self._plans[kind]
        if len(signals) != plan.n:
            _signal_set_error(plan, fid, node_id, signals)
        acc = 0
        for name, shift, _mask, mode, a, b, lo, hi, sna, choices in plan.fields:
            try:
                value = signals[name]
            except KeyError:
                _signal_set_error(plan, fid, node_id, signals)
            try:
                if value is None:
                    if sna is None:
                        raise EncodeError(
                            fid, _range_text(plan.spec, node_id, name, value, "has no SNA value")
                        )
                    raw = sna
                elif choices is not None:
                    raw = _choice_raw(plan.spec, fid, node_id, name, value, choices)
                elif not lo <= value <= hi:  # also refuses NaN
                    raise EncodeError(fid, _range_text(plan.spec, node_id, name, value))
                elif mode == _SCALED:
                    raw = round(value * a) - b
                else:
                    raw = int(value)
                    if raw != value:
                        raise EncodeError(
                            fid,
                            _range_text(plan.spec, node_id, name, value, "is not a whole number"),
                        )
            except TypeError as exc:
                raise EncodeError(
                    fid, _range_text(plan.spec, node_id, name, value, "is not a number")
                ) from exc
            acc |= raw << shift
        if plan.spec.e2e:
            try:
                acc |= (counter & 0xF) << 8
            except TypeError:
                raise EncodeError(
                    fid, f"{_who(plan.spec, node_id)}: alive counter {counter!r} is not an int"
                ) from None
            data = bytearray(acc.to_bytes(plan.length, "little"))
            table = e2e.CRC8_TABLE
            for byte in memoryview(data)[1:]:
                reg = table[reg ^ byte]
            data[0] = reg ^ 0xFF
        else:
            data = bytearray(acc.to_bytes(plan.length, "little"))
        return fid, data

    def encode(
        self,
        kind: str,
        node_id: int | None,
        signals: Mapping[str, Any],
        counter: int = 0,
        timestamp: float = 0.0,
    ) -> can.Message:
        """A ``can.Message`` for message ``kind`` of node ``node_id`` (``None`` for Sync).

        ``signals`` holds exactly the payload signals (:data:`SIGNALS`); the E2E fields are
        filled here: ``AliveCounter = counter % 16`` and the CRC. Raises :class:`EncodeError`
        for an unknown kind or node, a missing or unknown signal, or a value out of range.
        """
        fid, data = self.encode_data(kind, node_id, signals, counter)
        return can.Message(
            timestamp=timestamp,
            arbitration_id=fid,
            is_extended_id=False,
            dlc=len(data),
            data=data,
            check=False,
        )

    # ------------------------------------------------------------------ decode
    def decode(self, msg: can.Message) -> Decoded:
        """Decode and verify one frame (id, length, CRC); raises :class:`DecodeError`."""
        fid = msg.arbitration_id
        entry = self._rx.get(fid)
        if (
            entry is None
            or msg.is_extended_id
            or msg.is_remote_frame
            or msg.is_error_frame
            or msg.is_fd
        ):
            raise DecodeError(fid, DropReason.UNKNOWN_ID.value, _unknown_text(msg))
        return self._decode(fid, msg.data, entry)

    def decode_data(self, frame_id: int, data: bytes | bytearray) -> Decoded:
        """Decode and verify a standard-id classic frame given as id and data bytes."""
        entry = self._rx.get(frame_id)
        if entry is None:
            raise DecodeError(frame_id, DropReason.UNKNOWN_ID.value, "frame id is not ours")
        return self._decode(frame_id, data, entry)

    def _decode(self, fid: int, data, entry) -> Decoded:
        kind, node, plan, reg = entry
        if len(data) != plan.length:
            raise DecodeError(
                fid,
                DropReason.WRONG_LENGTH.value,
                f"{_who(plan.spec, node)}: {len(data)} data bytes, expected {plan.length}",
            )
        acc = int.from_bytes(data, "little")
        if plan.spec.e2e:
            table = e2e.CRC8_TABLE
            for byte in data[1:]:
                reg = table[reg ^ byte]
            if reg ^ 0xFF != data[0]:
                raise DecodeError(
                    fid,
                    DropReason.BAD_CRC.value,
                    f"{kind} node {node}: CRC 0x{data[0]:02X}, expected 0x{reg ^ 0xFF:02X}",
                )
            counter = (acc >> 8) & 0xF
        else:
            counter = None
        values: dict[str, Any] = {}
        for name, shift, mask, mode, a, b, _lo, _hi, sna, choices in plan.fields:
            raw = (acc >> shift) & mask
            if raw == sna:
                values[name] = None
            elif mode == _SCALED:
                values[name] = (raw + b) / a
            else:
                if choices is not None and raw not in choices:
                    # e.g. a heartbeat byte that is no NMT state: the CiA 301 heartbeat has
                    # no CRC, so this is what tells it from a stray 1-byte frame
                    raise DecodeError(
                        fid,
                        DropReason.BAD_VALUE.value,
                        f"{_who(plan.spec, node)}: {name} raw {raw} is not in its value table",
                    )
                values[name] = raw
        return Decoded(kind, node, values, counter, fid)

    # ------------------------------------------------------------------ receiver
    def checker(self, max_delta: int = 3, period_ms: float | None = None) -> FrameChecker:
        """A stateful receiver that also checks the alive counter per (kind, node) and the
        Sync sequence (``period_ms``: the scenario's Sync period, if known)."""
        return FrameChecker(self, max_delta, period_ms)

    # ------------------------------------------------------------------ info
    def signal(self, kind: str, name: str) -> SignalSpec:
        for sig in self.messages[kind].signals:
            if sig.name == name:
                return sig
        raise KeyError(f"{kind} has no signal {name}")


class Decoder(Protocol):
    """What a :class:`FrameChecker` decodes with: a :class:`Codec`, or a wrapper of one (a node
    group's shared decoder)."""

    def decode(self, msg: can.Message) -> Decoded: ...


class FrameChecker:
    """Receiver side of the E2E check: decode, verify, and track alive counters.

    Per (kind, node) it remembers the counter of the last accepted frame. A frame with the
    same counter is dropped as ``repeated_counter``; one whose counter advanced by more than
    ``max_delta`` (modulo 16; 1 is the normal step, 2..max_delta mean lost frames that are
    tolerated) is dropped as ``stale_counter``, and its counter becomes the new reference, so
    the sender is accepted again from its next frame on (in the manner of the AUTOSAR E2E
    resynchronisation; a rebooted node costs one dropped frame). The first frame of a
    sender is always accepted. Sync frames carry no counter or CRC; they are checked for id and
    length and by the Sync acceptance rule (:class:`dbc.syncrule.SyncRule`: the period
    ``period_ms`` when given, else the first Sync's; the tick one ahead of the last accepted
    one; a repeated or older tick is dropped, a jump is adopted only when the next Sync
    confirms it). Without this, any 8-byte frame on id 0x080 would move a node's clock. Every
    drop is counted by reason in :attr:`drops`.
    """

    def __init__(self, codec: Decoder, max_delta: int = 3, period_ms: float | None = None) -> None:
        if not 1 <= max_delta <= 15:
            raise ValueError(f"max_delta must be in 1..15, not {max_delta}")
        self.codec = codec
        self.max_delta = max_delta
        self.drops: Counter[str] = Counter()
        self.accepted = 0
        self._last: dict[tuple[str, int | None], int] = {}  # (kind, node) -> counter
        self.sync_rule = SyncRule(period_ms)

    def reset(self, kind: str | None = None, node_id: int | None = None) -> None:
        """Forget the counters (all, or of one sender, e.g. after it left the bus)."""
        if kind is None:
            self._last.clear()
            self.sync_rule.reset()
        elif kind == "Sync":
            self.sync_rule.reset()
        else:
            self._last.pop((kind, node_id), None)

    def check(self, msg: can.Message) -> Decoded:
        """Decode and verify ``msg``; raises :class:`DecodeError` (and counts it) on a drop."""
        try:
            d = self.codec.decode(msg)
        except DecodeError as exc:
            self.drops[exc.kind] += 1
            raise
        if d.counter is not None:
            key = (d.kind, d.node_id)
            last = self._last.get(key)
            if last is not None:
                delta = (d.counter - last) & 0xF
                if delta == 0:
                    self.drops[DropReason.REPEATED_COUNTER.value] += 1
                    raise DecodeError(
                        d.frame_id,
                        DropReason.REPEATED_COUNTER.value,
                        f"{d.kind} node {d.node_id}: alive counter {d.counter} repeated",
                    )
                if delta > self.max_delta:
                    self._last[key] = d.counter
                    self.drops[DropReason.STALE_COUNTER.value] += 1
                    raise DecodeError(
                        d.frame_id,
                        DropReason.STALE_COUNTER.value,
                        f"{d.kind} node {d.node_id}: alive counter jumped {last} -> "
                        f"{d.counter} (more than {self.max_delta})",
                    )
            self._last[key] = d.counter
        elif d.kind == "Sync":
            self._check_sync(d)
        self.accepted += 1
        return d

    def _check_sync(self, d: Decoded) -> None:
        """The Sync acceptance rule (dbc/syncrule.py); raises on a drop (counted)."""
        rule = self.sync_rule
        last, period = rule.last, rule.period_ms
        tick = int(d.signals["Tick"])
        reason = rule.judge(tick, d.signals["PeriodMs"])
        if reason is not None:
            self.drops[reason] += 1
            raise DecodeError(
                d.frame_id,
                reason,
                f"Sync tick {tick} period {d.signals['PeriodMs']} after tick {last} "
                f"period {period}",
            )

    def receive(self, msg: can.Message) -> Decoded | None:
        """Like :meth:`check`, but a dropped frame returns ``None`` (it is still counted)."""
        try:
            return self.check(msg)
        except DecodeError:
            return None


@functools.lru_cache(maxsize=1)
def get_codec() -> Codec:
    """The process-wide codec of the installed DBC, built on first use."""
    return Codec()


# ---------------------------------------------------------------------- helpers
@functools.lru_cache(maxsize=1)
def _generated_dbc() -> bytes:
    """The text ``python -m dbc.generate`` writes, as bytes."""
    from dbc.generate import render

    return render().encode("utf-8")


def _spec_from_layout(m: layout.Message) -> MessageSpec:
    where = f"dbc/layout.py: message {m.kind}"
    signals = []
    for s in sorted(m.signals, key=lambda s: s.start):
        table = dict(s.choices or {})
        if s.sna:
            table[(1 << s.length) - 1] = "SNA"
        signals.append(
            _signal_spec(
                where, s.name, s.start, s.length, s.scale, s.offset, s.minimum, s.maximum,
                s.unit, s.comment, table,
            )
        )  # fmt: skip
    return MessageSpec(
        kind=m.kind,
        dbc_frame_id=m.frame_id(NODE_ID_MIN if m.per_node else None),
        function_code=m.function_code if m.per_node else None,
        length=m.length,
        cycle_time_ms=m.cycle_ms,
        senders=(m.sender,),
        comment=m.comment,
        signals=tuple(signals),
        e2e=m.e2e,
    )


def _signal_shape(msg) -> tuple:
    """What must be equal in every node's copy of a message: the signals and their coding."""
    return tuple(
        (
            s.name,
            s.start,
            s.length,
            s.byte_order,
            s.is_signed,
            s.is_float,
            float(s.scale),
            float(s.offset),
            s.minimum,
            s.maximum,
            s.unit or "",
            tuple((int(k), str(v)) for k, v in (s.choices or {}).items()),
        )  # fmt: skip
        for s in sorted(msg.signals, key=lambda s: s.start)
    )


def _read_message(kind: str, msg, where: str, lay: layout.Message) -> MessageSpec:
    """The spec of one cantools message of ``kind`` (node 1's), checked against the layout."""
    by_name = {s.name: s for s in msg.signals}
    expected = set(SIGNALS[kind]) | (set(E2E_SIGNALS) if lay.e2e else set())
    if set(by_name) != expected:
        raise DbcError(
            f"{where}: signals {sorted(by_name)} differ from the expected {sorted(expected)}"
        )
    if lay.e2e:
        crc, ctr = by_name["Crc"], by_name["AliveCounter"]
        if (crc.start, crc.length, ctr.start, ctr.length) != (0, 8, 8, 4):
            raise DbcError(f"{where}: Crc must be bits 0..7 and AliveCounter bits 8..11")
    signals = []
    for sig in sorted(msg.signals, key=lambda s: s.start):
        if lay.e2e and sig.name in E2E_SIGNALS:
            continue
        if sig.byte_order != "little_endian" or sig.is_signed or sig.is_float:
            raise DbcError(f"{where}: signal {sig.name} must be unsigned Intel integer")
        if sig.minimum is None or sig.maximum is None:
            raise DbcError(f"{where}: signal {sig.name} has no range")
        signals.append(
            _signal_spec(
                where, sig.name, sig.start, sig.length, sig.scale, sig.offset, sig.minimum,
                sig.maximum, sig.unit or "", sig.comment or "",
                {int(k): str(v) for k, v in (sig.choices or {}).items()},
            )
        )  # fmt: skip
    comment = msg.comment or ""
    prefix = f"Node {NODE_ID_MIN}: "
    if lay.per_node and comment.startswith(prefix):
        comment = comment[len(prefix) :]
    return MessageSpec(
        kind=kind,
        dbc_frame_id=msg.frame_id,
        function_code=lay.function_code if lay.per_node else None,
        length=msg.length,
        cycle_time_ms=msg.cycle_time,
        senders=tuple(msg.senders),
        comment=comment,
        signals=tuple(signals),
        e2e=lay.e2e,
    )


def _signal_spec(
    where: str,
    name: str,
    start: int,
    length: int,
    scale: float,
    offset: float,
    minimum: float,
    maximum: float,
    unit: str,
    comment: str,
    table: dict[int, str],
) -> SignalSpec:
    """A checked :class:`SignalSpec`; ``table`` is the value table, SNA entry included."""
    mask = (1 << length) - 1
    choices = dict(table)
    sna = None
    for raw, label in list(choices.items()):
        if label == "SNA":
            if raw != mask:
                raise DbcError(f"{where}: signal {name}: SNA must be the all-ones raw value")
            sna = raw
            del choices[raw]
    scale, offset = float(scale), float(offset)
    lo, hi = float(minimum), float(maximum)
    raw_lo = round((lo - offset) / scale)
    raw_hi = round((hi - offset) / scale)
    for raw, limit in ((raw_lo, lo), (raw_hi, hi)):
        if not math.isclose(raw * scale + offset, limit, rel_tol=0, abs_tol=scale * 1e-6):
            raise DbcError(f"{where}: signal {name}: limit {limit} is not on the signal's grid")
    top = mask - 1 if sna is not None else mask
    if not 0 <= raw_lo <= raw_hi <= top:
        raise DbcError(f"{where}: signal {name}: range [{lo}, {hi}] does not fit its raw bits")
    if choices and name in _ENUMS:
        wanted = {int(m): m.name for m in _ENUMS[name]}
        if choices != wanted:
            raise DbcError(f"{where}: signal {name}: value table differs from {wanted}")
    return SignalSpec(
        name=name,
        start=start,
        length=length,
        scale=scale,
        offset=offset,
        minimum=lo,
        maximum=hi,
        unit=unit,
        choices=choices or None,
        sna=sna,
        comment=comment,
        raw_min=raw_lo,
        raw_max=raw_hi,
    )


def _make_plan(spec: MessageSpec) -> _Plan:
    fields = []
    for s in spec.signals:
        mask = (1 << s.length) - 1
        a: float
        b: float
        if s.is_integer:
            mode, a, b = _INT, 1, 0
        else:
            # value = (raw + b) / a with a = 1/scale and b = offset/scale, both whole numbers
            # for decimal scales; the division then rounds correctly to the nearest float.
            inv = 1.0 / s.scale
            a = round(inv) if math.isclose(inv, round(inv), rel_tol=1e-12) else inv
            ob = s.offset / s.scale
            b = round(ob) if math.isclose(ob, round(ob), rel_tol=1e-12, abs_tol=1e-9) else ob
            mode = _SCALED
        choices: dict[int | str, int | str] | None = None
        if s.choices is not None:
            choices = {raw: label for raw, label in s.choices.items()}
            for raw, label in s.choices.items():
                choices[label] = raw  # names accepted on encode too
        fields.append((s.name, s.start, mask, mode, a, b, s.minimum, s.maximum, s.sna, choices))
    return _Plan(
        spec, tuple(fields), frozenset(s.name for s in spec.signals), len(fields), spec.length
    )


def _who(spec: MessageSpec, node_id: int | None) -> str:
    return spec.kind if spec.function_code is None else f"{spec.kind} node {node_id}"


def _range_text(spec: MessageSpec, node_id, name: str, value, problem: str = "") -> str:
    sig = next(s for s in spec.signals if s.name == name)
    unit = f" {sig.unit}" if sig.unit else ""
    allowed = f"allowed [{sig.minimum:g}, {sig.maximum:g}]{unit}"
    if sig.sna is not None:
        allowed += " or None (SNA)"
    return f"{_who(spec, node_id)}: {name} = {value!r} {problem or 'out of range'}; {allowed}"


def _choice_raw(spec: MessageSpec, fid: int, node_id, name: str, value, choices) -> int:
    if isinstance(value, str):
        raw = choices.get(value)
    elif isinstance(value, int) and value in choices:
        raw = int(value)
    elif isinstance(value, float) and value.is_integer() and int(value) in choices:
        raw = int(value)
    else:
        raw = None
    if raw is None:
        table = ", ".join(f"{k} {v}" for k, v in choices.items() if isinstance(k, int))
        raise EncodeError(
            fid, f"{_who(spec, node_id)}: {name} = {value!r} not in its value table ({table})"
        )
    return raw


def _signal_set_error(plan: _Plan, fid: int, node_id, signals: Mapping[str, Any]) -> NoReturn:
    given = set(signals)
    unknown = sorted(given - plan.names)
    missing = sorted(plan.names - given)
    parts = []
    if unknown:
        parts.append(f"unknown signal(s) {', '.join(unknown)}")
    if missing:
        parts.append(f"missing signal(s) {', '.join(missing)}")
    expected = ", ".join(s.name for s in plan.spec.signals)
    raise EncodeError(
        fid, f"{_who(plan.spec, node_id)}: {'; '.join(parts)} (signals are: {expected})"
    )


def _bad_target(kind: str, node_id) -> str:
    if kind not in KINDS:
        return f"unknown message kind {kind!r} (one of {', '.join(KINDS)})"
    if kind == "Sync":
        return f"Sync carries no node-ID (got node_id={node_id!r}; pass None)"
    return f"{kind}: node_id must be an int {NODE_ID_MIN}..{NODE_ID_MAX}, not {node_id!r}"


def _unknown_text(msg: can.Message) -> str:
    if msg.is_error_frame:
        return "error frame"
    if msg.is_remote_frame:
        return "remote frame"
    if msg.is_extended_id:
        return "extended id is not ours"
    if msg.is_fd:
        return "CAN FD frame, expected classic CAN"
    return "frame id is not ours"
