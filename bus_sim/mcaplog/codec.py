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
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import can

from bus_sim.mcaplog.schema import FLAG_BITS

LOG = logging.getLogger("bus_sim.mcap_can")

_NS = 1_000_000_000
_MAX_U64 = 2**64 - 1

try:  # Python >= 3.11: reject anything that is not base64 (the fast path relies on it)
    binascii.a2b_base64(b"", strict_mode=True)

    def b64decode(data: bytes) -> bytes:
        return binascii.a2b_base64(data, strict_mode=True)

except TypeError:  # pragma: no cover - Python 3.10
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


def _prefix(raw: bytes) -> tuple[Any, ...] | None:
    """Decode and cache a frame prefix; ``None`` if it is not exactly our ten fields."""
    try:
        d = json.loads(raw + b"}")
    except ValueError:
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
    head = (channel, *flags, dlc, arbitration_id)
    if len(_prefixes) < _MAX_PREFIXES:
        _prefixes[raw] = head
    return head


def _frame_from_dict(d: Mapping[str, Any], default_channel: Any, log_time: int) -> can.Message:
    data = d.get("data") or ""
    ts = d.get("timestamp")
    return can.Message(
        timestamp=float(ts) if ts is not None else log_time / 1e9,
        arbitration_id=int(d.get("arbitration_id", 0)),
        is_extended_id=bool(d.get("is_extended_id", False)),
        is_remote_frame=bool(d.get("is_remote_frame", False)),
        is_error_frame=bool(d.get("is_error_frame", False)),
        is_fd=bool(d.get("is_fd", False)),
        bitrate_switch=bool(d.get("bitrate_switch", False)),
        error_state_indicator=bool(d.get("error_state_indicator", False)),
        is_rx=bool(d.get("is_rx", True)),
        dlc=d.get("dlc"),
        data=binascii.a2b_base64(data) if data else b"",
        channel=d["channel"] if "channel" in d else default_channel,
    )


def decode_frame(
    data: bytes, log_time: int, default_channel: Any, topic: str = ""
) -> can.Message | None:
    """The frame of a ``bess_hil.CanFrame`` payload (``None``, with a warning, if it is not one).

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
                return make_message(
                    float(data[j + 13 : k]),
                    aid,
                    ext,
                    rtr,
                    err,
                    chv,
                    dlc,
                    b64decode(data[k + 9 : -2]),
                    fd,
                    rx,
                    brs,
                    esi,
                )
            except (ValueError, binascii.Error):
                pass
    try:
        d = json.loads(data)
        if not isinstance(d, dict):
            raise ValueError("not a JSON object")
        return _frame_from_dict(d, default_channel, log_time)
    except (ValueError, TypeError, binascii.Error) as exc:
        LOG.warning("%s: skipping a frame that is not a bess_hil.CanFrame: %s", topic, exc)
        return None


def decode_batch(
    payload: bytes, log_time: int, default_channel: Any, topic: str = ""
) -> list[can.Message]:
    """The frames of a ``bess_hil.CanFrameBatch`` payload (none, with a warning, if damaged)."""
    try:
        d = json.loads(payload)
        ids = d["arbitration_id"]
        masks = d["flags"]
        dlcs = d["dlc"]
        deltas = d["dt_ns"]
        sizes = d.get("size") or dlcs
        data = b64decode(d["data"].encode("ascii"))
        stamps = d.get("timestamp")
        n = len(ids)
        if not (len(masks) == len(dlcs) == len(deltas) == len(sizes) == n):
            raise ValueError("columns of different lengths")
        if stamps is None:
            stamps = []
            t = log_time
            for dt in deltas:
                t += dt
                stamps.append(t / _NS)  # int / int: correctly rounded
        elif len(stamps) != n:
            raise ValueError("columns of different lengths")
        if sum(sizes) != len(data):
            raise ValueError("data length does not match the frame sizes")
        channel = d["channel"] if "channel" in d else default_channel
        make = make_message
        flags = _MASK_TO_FLAGS
        out: list[can.Message] = []
        append = out.append
        pos = 0
        for ts, aid, mask, dlc, size in zip(stamps, ids, masks, dlcs, sizes):
            ext, rtr, err, fd, brs, esi, rx = flags[mask]
            append(
                make(float(ts), aid, ext, rtr, err, channel, dlc, data[pos : pos + size],
                     fd, rx, brs, esi)
            )  # fmt: skip
            pos += size
        return out
    except (ValueError, TypeError, KeyError, IndexError, AttributeError, binascii.Error) as exc:
        LOG.warning("%s: skipping a message that is not a bess_hil.CanFrameBatch: %s", topic, exc)
        return []
