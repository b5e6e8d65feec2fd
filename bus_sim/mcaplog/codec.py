"""JSON text of CAN frames in bess-hil's two schemas, both ways (``can.Message`` <-> bytes).

:func:`encode_frame` writes one ``bess_hil.CanFrame`` object in a fixed field order (the
constant-per-stream part first, the varying values last); :func:`decode_frame` reads any JSON
object with those fields and this layout fast (its prefix before ``"timestamp"`` is decoded once
per identifier and channel). :func:`encode_batch` / :func:`decode_batch` do the same for the
compact ``bess_hil.CanFrameBatch`` form. Times are integer ns (MCAP ``log_time``).
"""

from __future__ import annotations

import binascii
import inspect
import json
import logging
import math
import sys
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import can

from bus_sim.mcaplog.schema import FLAG_BITS

LOG = logging.getLogger(__name__)

_NS = 1_000_000_000
_MAX_U64 = 2**64 - 1

if sys.version_info >= (3, 11):  # reject anything that is not base64 (the fast path relies on it)

    def b64decode(data: bytes) -> bytes:
        return binascii.a2b_base64(data, strict_mode=True)

else:  # pragma: no cover - Python 3.10
    import base64

    def b64decode(data: bytes) -> bytes:
        return base64.b64decode(data, validate=True)


def b64encode(data: Any) -> bytes:
    return binascii.b2a_base64(data, newline=False)


def timestamp_ns(ts: float) -> int:
    """Seconds (float) to integer nanoseconds, exact to the float, clamped to MCAP's u64."""
    sec = int(ts)
    ns = sec * _NS + round((ts - sec) * 1e9)
    if ns < 0:
        return 0
    return ns if ns <= _MAX_U64 else _MAX_U64


def json_safe(obj: Any) -> Any:
    """Replace non-finite floats (not valid JSON) by ``None``, recursively."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy scalars and arrays
        return json_safe(obj.tolist())
    return obj


def dumps(obj: Any) -> bytes:
    """Compact JSON; non-finite floats become ``null``."""
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
    except (ValueError, TypeError):
        return json.dumps(json_safe(obj), separators=(",", ":"), allow_nan=False).encode()


_FLAG_NAMES = (
    "is_extended_id",
    "is_remote_frame",
    "is_error_frame",
    "is_fd",
    "bitrate_switch",
    "error_state_indicator",
    "is_rx",
)

#: Our layout of a frame; the values: channel, flags fragment, dlc, id, timestamp, base64 data.
_FRAME_FORMAT = b'{"channel":%s,%s"dlc":%d,"arbitration_id":%d,"timestamp":%a,"data":"%s"}'

_ALL_FLAGS = [tuple(bool(bits >> i & 1) for i in range(7)) for bits in range(128)]
_FLAGS_OUT: dict[tuple[bool, ...], bytes] = {
    f: b"".join(
        b'"%s":%s,' % (name.encode(), b"true" if on else b"false")
        for name, on in zip(_FLAG_NAMES, f)
    )
    for f in _ALL_FLAGS
}
_FLAG_MASK_BITS = tuple(FLAG_BITS[name] for name in _FLAG_NAMES)
_FLAGS_TO_MASK: dict[tuple[bool, ...], int] = {
    f: sum(bit for bit, on in zip(_FLAG_MASK_BITS, f) if on) for f in _ALL_FLAGS
}
_MASK_TO_FLAGS: list[tuple[bool, ...]] = [
    tuple(bool(mask & bit) for bit in _FLAG_MASK_BITS) for mask in range(128)
]
_BATCH_FORMAT = (
    b'{"channel":%s,"dt_ns":[%s],%s"arbitration_id":[%s],"flags":[%s],"dlc":[%s],%s"data":"%s"}'
)


def channel_json(channel: Any) -> bytes:
    """The JSON value of a bus channel (a string, an integer or ``null``)."""
    value = channel if channel is None or isinstance(channel, (str, int)) else str(channel)
    return json.dumps(value).encode()


def _frame_dict(msg: can.Message) -> dict[str, Any]:
    """The JSON object of a frame, built field by field (the slow, general path)."""
    ts = float(msg.timestamp) if msg.timestamp is not None else 0.0
    channel = msg.channel
    if not (channel is None or isinstance(channel, (str, int))):
        channel = str(channel)
    return {
        "channel": channel,
        "is_extended_id": bool(msg.is_extended_id),
        "is_remote_frame": bool(msg.is_remote_frame),
        "is_error_frame": bool(msg.is_error_frame),
        "is_fd": bool(msg.is_fd),
        "bitrate_switch": bool(msg.bitrate_switch),
        "error_state_indicator": bool(msg.error_state_indicator),
        "is_rx": bool(msg.is_rx),
        "dlc": int(msg.dlc) if msg.dlc is not None else len(msg.data or b""),
        "arbitration_id": int(msg.arbitration_id),
        "timestamp": ts if math.isfinite(ts) else 0.0,
        "data": b64encode(bytes(msg.data or b"")).decode("ascii"),
    }


def encode_frame(msg: can.Message, channel_text: bytes) -> tuple[bytes, int]:
    """``(JSON payload, log time in ns)`` of a frame; ``channel_text`` is its channel's JSON."""
    ts = msg.timestamp
    try:
        if type(ts) is not float:
            ts = float(ts)
        sec = int(ts)  # ValueError/OverflowError on nan/inf
        log_time = sec * _NS + int((ts - sec) * 1e9 + 0.5)
        if log_time < 0 or log_time > _MAX_U64:
            log_time = 0 if log_time < 0 else _MAX_U64
        payload = _FRAME_FORMAT % (
            channel_text,
            _FLAGS_OUT[
                (
                    msg.is_extended_id,
                    msg.is_remote_frame,
                    msg.is_error_frame,
                    msg.is_fd,
                    msg.bitrate_switch,
                    msg.error_state_indicator,
                    msg.is_rx,
                )
            ],
            msg.dlc,
            msg.arbitration_id,
            ts,
            b64encode(msg.data),
        )
    except (TypeError, ValueError, KeyError, OverflowError):
        fields = _frame_dict(msg)
        return dumps(fields), timestamp_ns(fields["timestamp"])
    return payload, log_time


def frame_flags(msg: can.Message) -> int:
    """The ``bess_hil.CanFrameBatch`` flag mask of a frame."""
    try:
        return _FLAGS_TO_MASK[
            (
                msg.is_extended_id,
                msg.is_remote_frame,
                msg.is_error_frame,
                msg.is_fd,
                msg.bitrate_switch,
                msg.error_state_indicator,
                msg.is_rx,
            )
        ]
    except (KeyError, TypeError):
        return sum(bit for bit, name in zip(_FLAG_MASK_BITS, _FLAG_NAMES) if getattr(msg, name))


def encode_batch(
    channel_text: bytes,
    times: Sequence[Any],
    ids: Sequence[int],
    masks: Sequence[int],
    dlcs: Sequence[Any],
    datas: Sequence[Any],
) -> tuple[bytes, int]:
    """``(JSON payload, log time in ns)`` of one ``bess_hil.CanFrameBatch`` message; the
    columns are the frames' timestamps (s), ids, flag masks, dlcs and payloads."""
    stamps: list[float] = []
    ns: list[int] = []
    exact = True
    for ts in times:
        if type(ts) is not float:
            try:
                ts = float(ts) if ts is not None else 0.0
            except (TypeError, ValueError):
                ts = 0.0
        if not math.isfinite(ts):
            ts = 0.0
        if 0.0 <= ts < 1e10:
            sec = int(ts)
            t_ns = sec * _NS + int((ts - sec) * 1e9 + 0.5)
        else:
            t_ns = timestamp_ns(ts)
        if exact and t_ns / _NS != ts:  # int / int: correctly rounded
            exact = False
        stamps.append(ts)
        ns.append(t_ns)
    deltas = [0] + [b - a for a, b in zip(ns, ns[1:])]
    try:
        sizes = [len(d) for d in datas]
    except TypeError:  # data None
        datas = [bytes(d or b"") for d in datas]
        sizes = [len(d) for d in datas]
    if not all(type(d) is int for d in dlcs):
        dlcs = [int(d) if d is not None else n for d, n in zip(dlcs, sizes)]
    payload = _BATCH_FORMAT % (
        channel_text,
        ",".join(map(str, deltas)).encode(),
        b"" if exact else b'"timestamp":%s,' % dumps(stamps),
        ",".join(map(str, ids)).encode(),
        ",".join(map(str, masks)).encode(),
        ",".join(map(str, dlcs)).encode(),
        b"" if sizes == dlcs else b'"size":[%s],' % ",".join(map(str, sizes)).encode(),
        b64encode(b"".join(datas)),
    )
    return payload, ns[0]


# -- decoding ----------------------------------------------------------------------------------

_MESSAGE_ARGS = (
    "timestamp",
    "arbitration_id",
    "is_extended_id",
    "is_remote_frame",
    "is_error_frame",
    "channel",
    "dlc",
    "data",
    "is_fd",
    "is_rx",
    "bitrate_switch",
    "error_state_indicator",
)


def _message_factory() -> Callable[..., can.Message]:
    """``can.Message`` called with positional arguments (about twice as fast as keywords) when
    its signature has the order we pass; a keyword-calling wrapper otherwise."""
    try:
        names = tuple(inspect.signature(can.Message.__init__).parameters)[1:13]
    except (TypeError, ValueError):  # pragma: no cover
        names = ()
    if names == _MESSAGE_ARGS:
        return can.Message

    def make(*args: Any) -> can.Message:  # pragma: no cover - other python-can versions
        return can.Message(**dict(zip(_MESSAGE_ARGS, args, strict=True)))

    return make


make_message = _message_factory()

#: Decoded frame prefixes (the JSON text before ``,"timestamp":``) ->
#: (channel, ext, rtr, err, fd, brs, esi, rx, dlc, arbitration_id): one per frame identifier
#: and channel in a file, so a few hundred.
_prefixes: dict[bytes, tuple[Any, ...]] = {}
_MAX_PREFIXES = 1 << 14
_PREFIX_KEYS = frozenset(("channel", *_FLAG_NAMES, "dlc", "arbitration_id"))


# -- what a reader skips -----------------------------------------------------------------------

#: Largest arbitration id of a standard (11-bit) and of an extended (29-bit) frame.
MAX_STANDARD_ID = 0x7FF
MAX_EXTENDED_ID = 0x1FFFFFFF
#: Largest payload of a frame (CAN FD), bytes; the largest ``dlc`` python-can holds.
MAX_DATA = 64

#: Countable reasons a reader skips a frame or a message (the key of :class:`Skips`).
NOT_A_FRAME = "not a bess_hil.CanFrame"
NOT_A_BATCH = "not a bess_hil.CanFrameBatch"
BAD_ID = "arbitration id out of range (standard 0..0x7FF, extended 0..0x1FFFFFFF)"
BAD_TIME = "timestamp not a finite number"
BAD_DLC = f"dlc outside 0..{MAX_DATA}"
BAD_SIZE = f"payload longer than {MAX_DATA} bytes"
BAD_DT = "dt_ns takes a frame time outside 0..2^64-1 ns"


class FrameSkip(ValueError):
    """A frame or message a reader skips: ``reason`` is its countable kind (one of the
    constants above), the message adds the detail."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason} ({detail})" if detail else reason)

    def __reduce__(self):
        return (type(self), (self.reason, self.detail))


class Skips:
    """What a reader of ``name`` skipped, counted by ``(topic, what, reason)``; the first of
    each kind is a warning at once, a count of more at :meth:`report` (one line each), so a
    crafted file of a million bad frames costs a few lines, not a million."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.counts: Counter[tuple[str, str, str]] = Counter()

    def add(self, topic: str, what: str, reason: str, detail: str = "", n: int = 1) -> None:
        """``n`` ``what`` ("frame", "message") of ``topic`` skipped for ``reason``."""
        key = (topic, what, reason)
        if key not in self.counts and (self.name, key) not in _SAID:
            why = f"{reason} ({detail})" if detail else reason
            LOG.warning("%s: %s: skipping a %s: %s", self.name, topic, what, why)
            _SAID[(self.name, key)] = n
        self.counts[key] += n

    def total(self) -> int:
        return sum(self.counts.values())

    def report(self) -> None:
        """One warning per kind of which more were skipped than already said (a second read
        of the same file in this process, as ``export`` makes, says nothing new)."""
        for key, n in self.counts.items():
            if n > _SAID.get((self.name, key), 0):
                topic, what, reason = key
                LOG.warning("%s: %s: %d %ss skipped in all: %s", self.name, topic, n, what, reason)
                _SAID[(self.name, key)] = n


#: (file, (topic, what, reason)) -> the count already said in this process (:class:`Skips`).
_SAID: dict[tuple[str, tuple[str, str, str]], int] = {}


def _skip(
    skips: Skips | None, topic: str, what: str, exc: BaseException, default_reason: str
) -> None:
    reason = exc.reason if isinstance(exc, FrameSkip) else default_reason
    detail = exc.detail if isinstance(exc, FrameSkip) else " ".join(str(exc).split())[:120]
    if skips is not None:
        skips.add(topic, what, reason, detail)
    else:
        why = f"{reason} ({detail})" if detail else reason
        LOG.warning("%s: skipping a %s: %s", topic, what, why)


def check_id(aid: int, ext: bool, err: bool) -> None:
    """:class:`FrameSkip` for an arbitration id no CAN frame carries (an error frame's id is
    SocketCAN's error class: up to 29 bits, whatever ``ext``)."""
    if aid < 0 or aid > (MAX_EXTENDED_ID if ext or err else MAX_STANDARD_ID):
        kind = "an extended" if ext else ("an error" if err else "a standard")
        raise FrameSkip(BAD_ID, f"0x{aid:X} in {kind} frame" if aid >= 0 else f"{aid}")


def _prefix(raw: bytes) -> tuple[Any, ...] | None:
    """Decode and cache a frame prefix; ``None`` if it is not exactly our ten fields (with an
    id and dlc a frame can have)."""
    try:
        d = json.loads(raw + b"}")
    except (ValueError, RecursionError):
        return None
    if not isinstance(d, dict) or d.keys() != _PREFIX_KEYS:
        return None
    channel = d["channel"]
    flags = tuple(d[name] for name in _FLAG_NAMES)
    dlc = d["dlc"]
    arbitration_id = d["arbitration_id"]
    if not (channel is None or isinstance(channel, (str, int))):
        return None
    if not all(isinstance(f, bool) for f in flags):
        return None
    if type(dlc) is not int or type(arbitration_id) is not int:
        return None
    if not 0 <= dlc <= MAX_DATA:
        return None
    try:
        check_id(arbitration_id, flags[0], flags[2])
    except FrameSkip:
        return None
    head = (channel, *flags, dlc, arbitration_id)
    if len(_prefixes) < _MAX_PREFIXES:
        _prefixes[raw] = head
    return head


def _frame_from_dict(d: Mapping[str, Any], default_channel: Any, log_time: int) -> can.Message:
    """The frame of a JSON object with ``bess_hil.CanFrame``'s fields (any order; all but the
    arbitration id may be left out); :class:`FrameSkip` for one no CAN frame could be."""
    aid = d.get("arbitration_id")
    if type(aid) is not int:
        raise FrameSkip(NOT_A_FRAME, "no integer arbitration_id")
    flags = {}
    for name in _FLAG_NAMES:
        value = d.get(name, name == "is_rx")
        if type(value) is not bool:
            raise FrameSkip(NOT_A_FRAME, f"{name} is not a boolean")
        flags[name] = value
    check_id(aid, flags["is_extended_id"], flags["is_error_frame"])
    data = d.get("data") or ""
    if not isinstance(data, str):
        raise FrameSkip(NOT_A_FRAME, "data is not a base64 string")
    payload = b64decode("".join(data.split()).encode("ascii")) if data else b""  # line breaks ok
    if len(payload) > MAX_DATA:
        raise FrameSkip(BAD_SIZE, f"{len(payload)} bytes")
    dlc = d.get("dlc")
    if dlc is not None and (type(dlc) is not int or not 0 <= dlc <= MAX_DATA):
        raise FrameSkip(BAD_DLC, repr(dlc)[:20])
    ts = d.get("timestamp")
    if ts is None:
        ts = log_time / 1e9
    elif type(ts) not in (int, float) or not math.isfinite(ts):
        raise FrameSkip(BAD_TIME, repr(ts)[:20])
    channel = d["channel"] if "channel" in d else default_channel
    if not (channel is None or isinstance(channel, (str, int))) or isinstance(channel, bool):
        raise FrameSkip(NOT_A_FRAME, "channel is neither a string, an integer nor null")
    return can.Message(
        timestamp=float(ts),
        arbitration_id=aid,
        dlc=dlc,
        data=payload,
        channel=channel,
        **flags,
    )


def decode_frame(
    data: bytes,
    log_time: int,
    default_channel: Any,
    topic: str = "",
    skips: Skips | None = None,
) -> can.Message | None:
    """The frame of a ``bess_hil.CanFrame`` payload; ``None`` if it is not one, or not a frame
    a CAN bus could carry (an arbitration id beyond 11 or 29 bits, a dlc or payload beyond 64
    bytes, a timestamp that is not a finite number): counted in ``skips`` (a warning without).

    Our layout (:func:`encode_frame`) is read without a JSON parser for the varying part; any
    other JSON object with the same fields is read too.
    """
    j = data.find(b',"timestamp":')
    k = data.find(b',"data":"', j)
    if j > 0 and k > 0 and data[-1] == 125 and data[-2] == 34:
        head = _prefixes.get(data[:j])
        if head is None:
            head = _prefix(data[:j])
        if head is not None:
            chv, ext, rtr, err, fd, brs, esi, rx, dlc, aid = head
            try:
                ts = float(data[j + 13 : k])
                payload = b64decode(data[k + 9 : -2])
                if ts - ts == 0.0 and len(payload) <= MAX_DATA:  # else: the general path says why
                    return make_message(ts, aid, ext, rtr, err, chv, dlc, payload, fd, rx, brs, esi)
            except (ValueError, binascii.Error):
                pass
    try:
        d = json.loads(data)
        if not isinstance(d, dict):
            raise FrameSkip(NOT_A_FRAME, "not a JSON object")
        return _frame_from_dict(d, default_channel, log_time)
    except (ValueError, TypeError, RecursionError, binascii.Error) as exc:
        _skip(skips, topic, "frame", exc, NOT_A_FRAME)
        return None


_NUMBERS = {int, float}
_MAX_NS = 2**64 - 1
#: flag mask -> flags, for the masks a batch may hold (a dict: a negative mask is no index)
_FLAGS_OF_MASK: dict[int, tuple[bool, ...]] = dict(enumerate(_MASK_TO_FLAGS))


def _int_column(d: Mapping[str, Any], name: str, n: int | None) -> list[int]:
    """Column ``name`` of a batch: a list of integers (``sum``: a float in it makes a float, a
    string or null raises), of length ``n``."""
    col = d[name]
    if type(col) is not list or type(sum(col)) is not int:
        raise FrameSkip(NOT_A_BATCH, f"{name} is not a list of integers")
    if n is not None and len(col) != n:
        raise FrameSkip(NOT_A_BATCH, "columns of different lengths")
    return col


def decode_batch(
    payload: bytes,
    log_time: int,
    default_channel: Any,
    topic: str = "",
    skips: Skips | None = None,
) -> list[can.Message]:
    """The frames of a ``bess_hil.CanFrameBatch`` payload: none if the message is damaged (its
    columns not of one length or of integers, a flags mask beyond 0..127, a dlc or size beyond
    0..64, its data not their sizes, its ``dt_ns`` taking a frame time outside MCAP's
    0..2^64-1 ns), and without a frame whose id no CAN bus carries (as :func:`decode_frame`);
    each counted in ``skips`` (a warning without). A negative ``dt_ns`` is a frame written out
    of time order, and kept."""
    try:
        d = json.loads(payload)
        if not isinstance(d, dict):
            raise FrameSkip(NOT_A_BATCH, "not a JSON object")
        ids = _int_column(d, "arbitration_id", None)
        n = len(ids)
        masks = _int_column(d, "flags", n)
        dlcs = _int_column(d, "dlc", n)
        deltas = _int_column(d, "dt_ns", n)
        sizes = _int_column(d, "size", n) if d.get("size") else dlcs
        data_text = d["data"]
        if not isinstance(data_text, str):
            raise FrameSkip(NOT_A_BATCH, "data is not a base64 string")
        data = b64decode(data_text.encode("ascii"))
        if n and (min(dlcs) < 0 or max(dlcs) > MAX_DATA):
            raise FrameSkip(BAD_DLC, "dlc column")
        if sizes is not dlcs and n and (min(sizes) < 0 or max(sizes) > MAX_DATA):
            raise FrameSkip(BAD_SIZE if max(sizes) > MAX_DATA else NOT_A_BATCH, "size column")
        if sum(sizes) != len(data):
            raise FrameSkip(NOT_A_BATCH, "data length does not match the frame sizes")
        stamps = d.get("timestamp")
        if stamps is None:
            stamps = []
            t = log_time
            for dt in deltas:
                t += dt
                stamps.append(t / _NS)  # int / int: correctly rounded
            if (
                n
                and (t > _MAX_NS or min(deltas) < 0)
                and (min(stamps) < 0 or max(stamps) > _MAX_NS / _NS)
            ):
                low = min(stamps)
                raise FrameSkip(BAD_DT, f"to {low if low < 0 else max(stamps):.6g} s")
        elif type(stamps) is not list or len(stamps) != n:
            raise FrameSkip(NOT_A_BATCH, "columns of different lengths")
        elif not set(map(type, stamps)) <= _NUMBERS or not all(map(math.isfinite, stamps)):
            raise FrameSkip(BAD_TIME, "timestamp column")
        channel = d["channel"] if "channel" in d else default_channel
        if not (channel is None or isinstance(channel, (str, int))) or isinstance(channel, bool):
            raise FrameSkip(NOT_A_BATCH, "channel is neither a string, an integer nor null")
        suspect = n and (max(ids) > MAX_STANDARD_ID or min(ids) < 0)  # check each frame's id
        make = make_message
        flags = _FLAGS_OF_MASK
        out: list[can.Message] = []
        append = out.append
        pos = 0
        for ts, aid, mask, dlc, size in zip(stamps, ids, masks, dlcs, sizes):
            try:
                ext, rtr, err, fd, brs, esi, rx = flags[mask]
            except KeyError:
                raise FrameSkip(NOT_A_BATCH, f"flags mask {mask} outside 0..127") from None
            if suspect:
                try:
                    check_id(aid, ext, err)
                except FrameSkip as exc:
                    _skip(skips, topic, "frame", exc, NOT_A_BATCH)
                    pos += size
                    continue
            append(
                make(float(ts), aid, ext, rtr, err, channel, dlc, data[pos : pos + size],
                     fd, rx, brs, esi)
            )  # fmt: skip
            pos += size
        return out
    except (ValueError, TypeError, KeyError, IndexError, AttributeError, RecursionError,
            binascii.Error) as exc:  # fmt: skip
        _skip(skips, topic, "message", exc, NOT_A_BATCH)
        return []
