"""MCAP logs of bess-hil: CAN frames as JSON, a python-can writer/reader plugin, a JSON log API.

MCAP schema for CAN frames (the README copies this section)
-----------------------------------------------------------

No MCAP schema for CAN is established, so bess-hil defines its own:

- **Topic**: one per bus channel, ``/can/<channel>``, where ``<channel>`` is ``str(msg.channel)``
  (``can0`` when the frame has no channel).
- **Message encoding**: ``json`` (UTF-8, no whitespace).
- **Schema**: name ``bess_hil.CanFrame``, encoding ``jsonschema`` (see :data:`CAN_FRAME_SCHEMA`).
  Fields:

  ======================= ============================ =================================================
  field                   JSON type                    meaning
  ======================= ============================ =================================================
  timestamp               number                       time of the frame, s (``can.Message.timestamp``)
  arbitration_id          integer                      11- or 29-bit identifier
  is_extended_id          boolean                      29-bit identifier
  is_remote_frame         boolean                      remote transmission request
  is_error_frame          boolean                      error frame
  is_fd                   boolean                      CAN FD frame
  bitrate_switch          boolean                      CAN FD bit rate switch
  error_state_indicator   boolean                      CAN FD error state indicator
  is_rx                   boolean                      received (true) or sent (false) by the logger
  dlc                     integer                      data length (bytes, as python-can counts it)
  data                    string                       payload, base64 (RFC 4648, with padding)
  channel                 string, integer or null      bus channel as python-can named it
  ======================= ============================ =================================================

  All twelve fields are always written, in the order ``channel``, the seven flags, ``dlc``,
  ``arbitration_id``, ``timestamp``, ``data`` (readers must not rely on the order: ours reads any
  order, and this one fast).
- **Times**: MCAP ``log_time`` = ``publish_time`` = the frame timestamp in integer nanoseconds
  (clamped at 0). ``timestamp`` keeps the exact float, so a round trip returns the very same
  ``can.Message`` (``msg.equals(original)`` holds, timestamp included).
- **Chunks**: zstd-compressed, closed when they hold :data:`DEFAULT_CHUNK_SIZE` bytes of records or
  are :data:`DEFAULT_CHUNK_SECONDS` old, and flushed to the OS at once, so a killed process leaves
  every finished chunk readable (:class:`McapReader` reads such a file up to the last finished
  chunk and sets ``truncated``).
- **Indexes**: a summary (schemas, channels, statistics, chunk and metadata indexes) is always
  written on close. Message index records (16 bytes per message, uncompressed) are written by
  :class:`McapLog` by default, since Foxglove needs them; the python-can writer
  :class:`McapWriter` leaves them out by default to keep plain bus logs compact
  (``can.Logger("x.mcap", message_index=True)`` writes them).

Compact form (optional second schema)
-------------------------------------

A writer given ``frames_per_message=N`` (N > 1: ``McapWriter(path, frames_per_message=256)``,
``can.Logger("x.mcap", frames_per_message=256)``, ``McapLog(path, frames_per_message=256)``)
writes the ``/can/<channel>`` topics with the schema ``bess_hil.CanFrameBatch``
(:data:`CAN_FRAME_BATCH_SCHEMA`) instead: one JSON message holds up to N consecutive frames of
one channel as columns, with exactly the information of ``bess_hil.CanFrame``:

  ============== ================================ ==============================================
  field          JSON type                        meaning
  ============== ================================ ==============================================
  channel        string, integer or null          bus channel (one per message)
  dt_ns          array of integers                frame time minus the previous frame's time, ns
                                                  (the first frame: minus the message log_time,
                                                  so 0)
  timestamp      array of numbers (optional)      exact frame times, s; written only when some
                                                  frame's float timestamp is not the correctly
                                                  rounded (ns time / 1e9); then authoritative
  arbitration_id array of integers                identifiers
  flags          array of integers                bit mask: 1 is_extended_id, 2 is_remote_frame,
                                                  4 is_error_frame, 8 is_fd, 16 bitrate_switch,
                                                  32 error_state_indicator, 64 is_rx
  dlc            array of integers                data length (python-can's dlc)
  size           array of integers (optional)     payload bytes per frame; absent: equal to dlc
  data           string                           all payloads concatenated, base64
  ============== ================================ ==============================================

Frame i's time in ns is log_time + dt_ns[0] + ... + dt_ns[i]; its timestamp is that over 1e9,
correctly rounded to a double (Python: ``ns / 1_000_000_000``), or ``timestamp[i]`` when
present. A message's log_time = publish_time = its first frame's time. A batch is written when
it holds N frames, when a frame of another channel comes (so frames stay in log-time order
across channels), when it is ``chunk_seconds`` old, and on flush and close; a killed writer
loses at most the open batch and chunk. :class:`McapReader` reads both schemas (also mixed in
one file) and yields the same ``can.Message`` objects. On the benchmark's frames (bench/
bench_mcap.py, N = 256) this form is 0.81 x (random payloads) and 0.91 x (signal payloads)
BLF's bytes per frame, and writes and reads faster than BLF; the per-frame form stays the
default (Foxglove plots each field of each frame; bess-hil run logs use it).

Other topics of a run log (decoded signals, ``/sim/truth``, ...) are JSON too, each with its own
JSON schema, written through :meth:`McapLog.add_channel` / :meth:`McapLog.write_json` and read
with :func:`iter_json`. Run metadata are MCAP metadata records (:meth:`McapLog.add_metadata`).

python-can plugin
-----------------

``pyproject.toml`` registers :class:`McapWriter` and :class:`McapReader` for the suffix ``.mcap``
under the entry points ``can.io.message_writer`` and ``can.io.message_reader``, so
``can.Logger("x.mcap")``, ``can.LogReader("x.mcap")``, ``python -m can.logger -f x.mcap``,
``python -m can.player x.mcap`` and ``python -m can.logconvert x.mcap x.blf`` use them.

The MCAP records are written and read by this module itself (the layout of the MCAP 0
specification); the ``mcap`` package reads our files and is used by the tests to check them.
"""

from __future__ import annotations

import binascii
import heapq
import inspect
import io
import itertools
import json
import logging
import math
import os
import struct
import threading
import time
import zlib
from array import array
from collections.abc import Callable, Iterator, Mapping
from typing import IO, Any, BinaryIO

import can
from can.io.generic import MessageReader, SizedMessageWriter

from bms_node.errors import LogFileError

try:
    import zstandard
except ImportError:  # pragma: no cover - zstandard is a dependency
    zstandard = None

__all__ = [
    "CAN_FRAME_BATCH_SCHEMA",
    "CAN_FRAME_BATCH_SCHEMA_NAME",
    "CAN_FRAME_SCHEMA",
    "CAN_FRAME_SCHEMA_NAME",
    "DEFAULT_CHUNK_SECONDS",
    "DEFAULT_CHUNK_SIZE",
    "McapLog",
    "McapReader",
    "McapWriter",
    "frame_topic",
    "iter_json",
]

LOG = logging.getLogger(__name__)

#: Name of the JSON schema of the ``/can/<channel>`` topics.
CAN_FRAME_SCHEMA_NAME = "bess_hil.CanFrame"

#: The JSON schema of one CAN frame (see the module docstring).
CAN_FRAME_SCHEMA: dict[str, Any] = {
    "title": CAN_FRAME_SCHEMA_NAME,
    "description": "One CAN or CAN FD frame as python-can's can.Message holds it.",
    "type": "object",
    "properties": {
        "timestamp": {"type": "number", "description": "time of the frame, s"},
        "arbitration_id": {"type": "integer", "minimum": 0, "maximum": 0x1FFFFFFF},
        "is_extended_id": {"type": "boolean"},
        "is_remote_frame": {"type": "boolean"},
        "is_error_frame": {"type": "boolean"},
        "is_fd": {"type": "boolean"},
        "bitrate_switch": {"type": "boolean"},
        "error_state_indicator": {"type": "boolean"},
        "is_rx": {"type": "boolean"},
        "dlc": {"type": "integer", "minimum": 0, "maximum": 64},
        "data": {"type": "string", "contentEncoding": "base64"},
        "channel": {"type": ["string", "integer", "null"]},
    },
    "required": [
        "timestamp",
        "arbitration_id",
        "is_extended_id",
        "is_remote_frame",
        "is_error_frame",
        "is_fd",
        "bitrate_switch",
        "error_state_indicator",
        "is_rx",
        "dlc",
        "data",
        "channel",
    ],
}

#: Name of the JSON schema of the compact form of ``/can/<channel>`` (several frames per MCAP
#: message), written when a writer is given ``frames_per_message`` > 1.
CAN_FRAME_BATCH_SCHEMA_NAME = "bess_hil.CanFrameBatch"

#: Flag bits of :data:`CAN_FRAME_BATCH_SCHEMA`'s ``flags`` (the booleans of ``bess_hil.CanFrame``).
FLAG_BITS: dict[str, int] = {
    "is_extended_id": 1,
    "is_remote_frame": 2,
    "is_error_frame": 4,
    "is_fd": 8,
    "bitrate_switch": 16,
    "error_state_indicator": 32,
    "is_rx": 64,
}

_INT_ARRAY = {"type": "array", "items": {"type": "integer"}}

#: The JSON schema of a batch of frames: the fields of ``bess_hil.CanFrame`` as columns.
CAN_FRAME_BATCH_SCHEMA: dict[str, Any] = {
    "title": CAN_FRAME_BATCH_SCHEMA_NAME,
    "description": "Consecutive CAN or CAN FD frames of one channel, field by field as columns"
    " (frame i is element i of every array). Holds exactly what bess_hil.CanFrame holds.",
    "type": "object",
    "properties": {
        "channel": {"type": ["string", "integer", "null"]},
        "dt_ns": {
            **_INT_ARRAY,
            "description": "frame time minus the previous frame's (the first: minus the MCAP"
            " log_time), ns; frame time, s = (log_time + sum of dt_ns up to i) / 1e9, correctly"
            " rounded to a double",
        },
        "timestamp": {
            "type": "array",
            "items": {"type": "number"},
            "description": "the exact frame timestamps, s; present only when some timestamp is"
            " not the correctly rounded ns time / 1e9 (then it is authoritative)",
        },
        "arbitration_id": _INT_ARRAY,
        "flags": {
            **_INT_ARRAY,
            "description": "bit mask: 1 is_extended_id, 2 is_remote_frame, 4 is_error_frame,"
            " 8 is_fd, 16 bitrate_switch, 32 error_state_indicator, 64 is_rx",
        },
        "dlc": _INT_ARRAY,
        "size": {
            **_INT_ARRAY,
            "description": "payload bytes per frame; present only when some frame's payload"
            " length differs from its dlc (absent: size = dlc)",
        },
        "data": {
            "type": "string",
            "contentEncoding": "base64",
            "description": "the payloads of all frames, concatenated, base64",
        },
    },
    "required": ["channel", "dt_ns", "arbitration_id", "flags", "dlc", "data"],
}

#: Topic prefix of raw CAN frames.
CAN_TOPIC_PREFIX = "/can/"

#: Channel name used in the topic of frames without a channel.
DEFAULT_CHANNEL = "can0"

#: A chunk is closed once its uncompressed records reach this many bytes (about 2000 classic
#: frames): large enough for zstd to compress well, small enough that a killed run loses little.
DEFAULT_CHUNK_SIZE = 512 * 1024

#: ... or once it is this many seconds (wall clock) old, so that slow topics reach the disk too
#: (checked on each write: a chunk is closed by the first message after the deadline).
DEFAULT_CHUNK_SECONDS = 1.0

#: zstd level: 1 is both the fastest and, on CAN frames, about as small as level 3.
DEFAULT_COMPRESSION_LEVEL = 1

MAGIC = b"\x89MCAP0\r\n"

# Opcodes of the MCAP 0 records.
OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_CHUNK_INDEX = 0x08
OP_STATISTICS = 0x0B
OP_METADATA = 0x0C
OP_METADATA_INDEX = 0x0D
OP_SUMMARY_OFFSET = 0x0E
OP_DATA_END = 0x0F

_REC = struct.Struct("<BQ")  # opcode, content length
_MSG = struct.Struct("<BQHIQQ")  # message record: opcode, length, channel, sequence, log, publish
_MSG_HEADER_SIZE = _MSG.size  # 31
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_CHUNK_HEAD = struct.Struct("<QQQI")  # start, end, uncompressed size, uncompressed crc
_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset start, crc
_FOOTER_SIZE = _FOOTER.size  # 29

_NS = 1_000_000_000
_MAX_U64 = 2**64 - 1

try:  # Python >= 3.11: reject anything that is not base64 (our fast path relies on it)
    binascii.a2b_base64(b"", strict_mode=True)

    def _b64decode(data: bytes) -> bytes:
        return binascii.a2b_base64(data, strict_mode=True)

except TypeError:  # pragma: no cover - Python 3.10
    import base64

    def _b64decode(data: bytes) -> bytes:
        return base64.b64decode(data, validate=True)


def _b64encode(data: Any) -> bytes:
    return binascii.b2a_base64(data, newline=False)


def frame_topic(channel: Any) -> str:
    """The MCAP topic of frames of ``channel`` (``/can/can0`` when it is ``None``)."""
    return CAN_TOPIC_PREFIX + (
        DEFAULT_CHANNEL if channel is None or channel == "" else str(channel)
    )


def _timestamp_ns(ts: float) -> int:
    """Seconds (float) to integer nanoseconds, exact to the float, clamped to MCAP's u64."""
    sec = int(ts)
    ns = sec * _NS + round((ts - sec) * 1e9)
    if ns < 0:
        return 0
    return ns if ns <= _MAX_U64 else _MAX_U64


# --------------------------------------------------------------------------------------------
# Record encoding helpers
# --------------------------------------------------------------------------------------------


def _str(value: str) -> bytes:
    raw = value.encode("utf-8")
    return _U32.pack(len(raw)) + raw


def _bytes32(value: bytes) -> bytes:
    return _U32.pack(len(value)) + value


def _str_map(mapping: Mapping[str, str]) -> bytes:
    body = b"".join(_str(str(k)) + _str(str(v)) for k, v in mapping.items())
    return _U32.pack(len(body)) + body


def _record(opcode: int, body: bytes) -> bytes:
    return _REC.pack(opcode, len(body)) + body


# Flag fragments of our own frame layout: (ext, rtr, err, fd, brs, esi, rx) -> JSON text.
_FLAG_NAMES = (
    "is_extended_id",
    "is_remote_frame",
    "is_error_frame",
    "is_fd",
    "bitrate_switch",
    "error_state_indicator",
    "is_rx",
)


def _flag_fragment(flags: tuple[bool, ...]) -> bytes:
    return b"".join(
        b'"%s":%s,' % (name.encode(), b"true" if value else b"false")
        for name, value in zip(_FLAG_NAMES, flags)
    )


#: Our layout of a frame; the values: channel, flags fragment, dlc, id, timestamp, base64 data.
#: The constant-per-stream part comes first, the varying values last (the reader caches the
#: decoded prefix; zstd sees one run of varying bytes per frame).
_FRAME_FORMAT = b'{"channel":%s,%s"dlc":%d,"arbitration_id":%d,"timestamp":%a,"data":"%s"}'

_ALL_FLAGS = [tuple(bool(bits >> i & 1) for i in range(7)) for bits in range(128)]
_FLAGS_OUT: dict[tuple[bool, ...], bytes] = {f: _flag_fragment(f) for f in _ALL_FLAGS}

# The same seven flags (in _FLAG_NAMES order) as the bit mask of bess_hil.CanFrameBatch, and
# back: bit mask -> (ext, rtr, err, fd, brs, esi, rx).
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


def _json_safe(obj: Any) -> Any:
    """Replace non-finite floats (not valid JSON) by ``None``, recursively."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy scalars and arrays
        return _json_safe(obj.tolist())
    return obj


def _dumps(obj: Any) -> bytes:
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
    except (ValueError, TypeError):
        return json.dumps(_json_safe(obj), separators=(",", ":"), allow_nan=False).encode()


def _frame_dict(msg: can.Message) -> dict[str, Any]:
    """The JSON object of a frame, built field by field (the slow, general path)."""
    ts = float(msg.timestamp) if msg.timestamp is not None else 0.0
    return {
        "channel": msg.channel if isinstance(msg.channel, (str, int)) else _channel_name(msg),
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
        "data": _b64encode(bytes(msg.data or b"")).decode("ascii"),
    }


def _channel_name(msg: can.Message) -> str | None:
    return None if msg.channel is None else str(msg.channel)


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


class McapLog:
    """An MCAP file being written: JSON channels, CAN frames, metadata; a context manager.

    :param file: path, or a binary file object opened for writing (not closed by :meth:`close`).
    :param chunk_size: close a chunk at this many bytes of uncompressed records.
    :param chunk_seconds: ... or when it is this old (wall clock); ``None`` for size only.
    :param compression_level: zstd level (``0`` for uncompressed chunks).
    :param message_index: write MCAP message index records (Foxglove needs them; 16 bytes per
        message).
    :param library: the ``library`` field of the MCAP header.
    :param frames_per_message: ``1`` (default): one ``bess_hil.CanFrame`` message per frame.
        More: up to this many consecutive frames of a channel per ``bess_hil.CanFrameBatch``
        message (the compact form: no larger than BLF; a batch is also closed when the channel
        changes or it is ``chunk_seconds`` old, and by :meth:`flush` and :meth:`close`).

    Thread-safe. :meth:`close` always finishes the file (summary, footer, magic), also after an
    exception or Ctrl-C when used as ``with McapLog(path) as log: ...``.
    """

    def __init__(
        self,
        file: str | os.PathLike[str] | BinaryIO,
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        chunk_seconds: float | None = DEFAULT_CHUNK_SECONDS,
        compression_level: int = DEFAULT_COMPRESSION_LEVEL,
        message_index: bool = True,
        profile: str = "",
        library: str | None = None,
        frames_per_message: int = 1,
    ) -> None:
        if int(frames_per_message) < 1:
            raise ValueError(f"frames_per_message {frames_per_message}: must be at least 1")
        self._per_message = int(frames_per_message)
        self._batch_key: Any = None
        self._batch: tuple[list[Any], list[int], list[int], list[Any], list[Any]] = (
            [],
            [],
            [],
            [],
            [],
        )
        self._batch_opened = 0.0
        if self._per_message > 1:
            self.write_frame = self._write_frame_batched  # type: ignore[method-assign]
        if isinstance(file, (str, os.PathLike)):
            self.name = os.fspath(file)
            try:
                self._file: IO[bytes] = open(self.name, "wb")  # noqa: SIM115 - closed in close()
            except OSError as exc:
                raise LogFileError(f"{self.name}: cannot write: {exc.strerror or exc}") from exc
            self._own_file = True
        else:
            self.name = getattr(file, "name", "<stream>")
            self._file = file
            self._own_file = False
        self._lock = threading.Lock()
        self._closed = False
        self._chunk_size = int(chunk_size)
        self._chunk_seconds = chunk_seconds
        self._message_index = message_index
        if compression_level and zstandard is None:  # pragma: no cover
            raise LogFileError("zstandard is not installed: cannot write zstd chunks")
        self._compressor = (
            zstandard.ZstdCompressor(level=compression_level) if compression_level else None
        )
        self._pos = 0  # bytes written to the file so far
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._schema_records: list[bytes] = []
        self._channels: dict[str, int] = {}
        self._channel_records: list[bytes] = []
        self._channel_counts: dict[int, int] = {}
        self._frame_channels: dict[Any, tuple[int, bytes]] = {}
        self._chunk_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._message_count = 0
        self._chunk_count = 0
        self._metadata_count = 0
        self._start_time: int | None = None
        self._end_time = 0
        self._new_chunk()
        from bus_sim import __version__

        self._write(MAGIC)
        self._write(_record(OP_HEADER, _str(profile) + _str(library or f"bess-hil {__version__}")))
        self._file.flush()

    # -- context manager -----------------------------------------------------------------------

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __del__(self) -> None:  # last resort: a forgotten log still gets its summary
        try:
            if not self._closed:
                self.close()
        except Exception:  # noqa: BLE001 - never raise from a finaliser
            pass

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def message_count(self) -> int:
        return self._message_count

    def file_size(self) -> int:
        """Bytes written so far plus the uncompressed size of the open chunk."""
        return self._pos + self._chunk_len

    # -- channels ------------------------------------------------------------------------------

    def add_channel(
        self,
        topic: str,
        schema_name: str | None = None,
        json_schema: Mapping[str, Any] | None = None,
        metadata: Mapping[str, str] | None = None,
    ) -> int:
        """Register a JSON topic (once; later calls return the same id) and return its id.

        ``json_schema`` is the JSON schema of the messages (``None`` for a schemaless channel).
        """
        with self._lock:
            return self._add_channel(topic, schema_name, json_schema, metadata)

    def _add_channel(
        self,
        topic: str,
        schema_name: str | None,
        json_schema: Mapping[str, Any] | None,
        metadata: Mapping[str, str] | None,
    ) -> int:
        # caller holds the lock
        known = self._channels.get(topic)
        if known is not None:
            return known
        self._check_open()
        schema_id = 0
        if json_schema is not None:
            data = json.dumps(json_schema, separators=(",", ":"), sort_keys=True).encode()
            name = schema_name or str(json_schema.get("title", topic))
            key = (name, "jsonschema", data)
            schema_id = self._schemas.get(key, 0)
            if not schema_id:
                schema_id = len(self._schemas) + 1
                self._schemas[key] = schema_id
                rec = _record(
                    OP_SCHEMA,
                    _U16.pack(schema_id) + _str(name) + _str("jsonschema") + _bytes32(data),
                )
                self._schema_records.append(rec)
                self._add_to_chunk(rec)
        channel_id = len(self._channels) + 1
        if channel_id > 0xFFFF:
            raise ValueError("an MCAP file holds at most 65535 channels")
        rec = _record(
            OP_CHANNEL,
            _U16.pack(channel_id)
            + _U16.pack(schema_id)
            + _str(topic)
            + _str("json")
            + _str_map(metadata or {}),
        )
        self._channels[topic] = channel_id
        self._channel_records.append(rec)
        self._channel_counts[channel_id] = 0
        self._add_to_chunk(rec)
        return channel_id

    def _frame_channel(self, channel: Any) -> tuple[int, bytes]:
        with self._lock:
            return self._frame_channel_locked(channel)

    def _frame_channel_locked(self, channel: Any) -> tuple[int, bytes]:
        # caller holds the lock
        try:
            known = self._frame_channels.get(channel)
        except TypeError:  # unhashable channel object
            channel = str(channel)
            known = self._frame_channels.get(channel)
        if known is not None:
            return known
        if self._per_message > 1:
            name, schema = CAN_FRAME_BATCH_SCHEMA_NAME, CAN_FRAME_BATCH_SCHEMA
        else:
            name, schema = CAN_FRAME_SCHEMA_NAME, CAN_FRAME_SCHEMA
        channel_id = self._add_channel(frame_topic(channel), name, schema, None)
        value = channel if channel is None or isinstance(channel, (str, int)) else str(channel)
        entry = (channel_id, json.dumps(value).encode())
        self._frame_channels[channel] = entry
        return entry

    # -- messages ------------------------------------------------------------------------------

    def write_json(
        self,
        topic: str | int,
        obj: Any,
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> None:
        """Write one JSON message on ``topic`` (a registered topic name or channel id).

        ``obj`` is anything ``json.dumps`` takes (non-finite floats become ``null``), or the
        already serialised JSON as ``bytes`` (fast path for fixed-shape records).
        """
        if isinstance(topic, int):
            channel_id = topic
            if channel_id not in self._channel_counts:
                raise ValueError(f"{self.name}: unknown MCAP channel id {channel_id}")
        else:
            try:
                channel_id = self._channels[topic]
            except KeyError:
                raise ValueError(
                    f"{self.name}: topic {topic!r} has no channel: call add_channel() first"
                ) from None
        payload = obj if isinstance(obj, (bytes, bytearray, memoryview)) else _dumps(obj)
        log_time = int(log_time_ns)
        if log_time < 0:
            log_time = 0
        publish = log_time if publish_time_ns is None else int(publish_time_ns)
        with self._lock:
            self._add_message(channel_id, log_time, publish, payload)

    def write_frame(self, msg: can.Message) -> None:
        """Write a CAN frame on ``/can/<channel>`` in the ``bess_hil.CanFrame`` layout."""
        try:
            channel_id, channel_json = self._frame_channels[msg.channel]
        except (KeyError, TypeError):
            channel_id, channel_json = self._frame_channel(msg.channel)
        ts = msg.timestamp
        try:
            if type(ts) is not float:
                ts = float(ts)
            sec = int(ts)  # ValueError/OverflowError on nan/inf
            log_time = sec * _NS + int((ts - sec) * 1e9 + 0.5)
            if log_time < 0 or log_time > _MAX_U64:
                log_time = 0 if log_time < 0 else _MAX_U64
            payload = _FRAME_FORMAT % (
                channel_json,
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
                _b64encode(msg.data),
            )
        except (TypeError, ValueError, KeyError, OverflowError):
            fields = _frame_dict(msg)
            payload = _dumps(fields)
            log_time = _timestamp_ns(fields["timestamp"])
        # the body of _add_message, inlined: this is the hot path of bus logging
        with self._lock:
            if self._closed:
                raise ValueError(f"{self.name}: MCAP log is closed")
            entry = self._chunk_messages.get(channel_id)
            if entry is None:
                entry = self._chunk_messages[channel_id] = (array("Q"), array("Q"))
            entry[0].append(log_time)
            if self._message_index:
                entry[1].append(self._chunk_len)
            parts = self._chunk_parts
            size = len(payload)
            parts.append(_MSG.pack(OP_MESSAGE, 22 + size, channel_id, 0, log_time, log_time))
            parts.append(payload)
            self._chunk_len += _MSG_HEADER_SIZE + size
            if self._chunk_len >= self._chunk_size:
                self._finish_chunk()
            elif self._chunk_too_old():
                self._finish_chunk()

    def _write_frame_batched(self, msg: can.Message) -> None:
        """:meth:`write_frame` with ``frames_per_message`` > 1: collect, write per batch."""
        channel = msg.channel
        try:
            flags = _FLAGS_TO_MASK[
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
            flags = sum(
                bit for bit, name in zip(_FLAG_MASK_BITS, _FLAG_NAMES) if getattr(msg, name)
            )
        with self._lock:
            if self._closed:
                raise ValueError(f"{self.name}: MCAP log is closed")
            if self._batch[0] and channel is not self._batch_key and channel != self._batch_key:
                self._flush_batch()
            times, ids, masks, dlcs, datas = self._batch
            if not times:
                self._batch_key = channel
                self._batch_opened = time.monotonic()
            times.append(msg.timestamp)
            ids.append(msg.arbitration_id)
            masks.append(flags)
            dlcs.append(msg.dlc)
            datas.append(msg.data)
            if len(times) >= self._per_message or (
                self._chunk_seconds is not None
                and time.monotonic() - self._batch_opened > self._chunk_seconds
            ):
                self._flush_batch()

    def _flush_batch(self) -> None:
        """Write the collected frames as one ``bess_hil.CanFrameBatch`` message (lock held)."""
        times, ids, masks, dlcs, datas = self._batch
        if not times:
            return
        self._batch = ([], [], [], [], [])
        channel_id, channel_json = self._frame_channel_locked(self._batch_key)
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
                t_ns = _timestamp_ns(ts)
            if exact and t_ns / _NS != ts:  # int / int: correctly rounded
                exact = False
            stamps.append(ts)
            ns.append(t_ns)
        log_time = ns[0]
        deltas = [0] + [b - a for a, b in zip(ns, ns[1:])]
        try:
            sizes = [len(d) for d in datas]
        except TypeError:  # data None
            datas = [bytes(d or b"") for d in datas]
            sizes = [len(d) for d in datas]
        if not all(type(d) is int for d in dlcs):
            dlcs = [int(d) if d is not None else n for d, n in zip(dlcs, sizes)]
        payload = _BATCH_FORMAT % (
            channel_json,
            ",".join(map(str, deltas)).encode(),
            b"" if exact else b'"timestamp":%s,' % _dumps(stamps),
            ",".join(map(str, ids)).encode(),
            ",".join(map(str, masks)).encode(),
            ",".join(map(str, dlcs)).encode(),
            b"" if sizes == dlcs else b'"size":[%s],' % ",".join(map(str, sizes)).encode(),
            _b64encode(b"".join(datas)),
        )
        self._add_message(channel_id, log_time, log_time, payload)

    def _add_message(self, channel_id: int, log_time: int, publish_time: int, payload: Any) -> None:
        # caller holds the lock
        if self._closed:
            raise ValueError(f"{self.name}: MCAP log is closed")
        entry = self._chunk_messages.get(channel_id)
        if entry is None:
            entry = self._chunk_messages[channel_id] = (array("Q"), array("Q"))
        entry[0].append(log_time)
        if self._message_index:
            entry[1].append(self._chunk_len)
        parts = self._chunk_parts
        parts.append(
            _MSG.pack(OP_MESSAGE, 22 + len(payload), channel_id, 0, log_time, publish_time)
        )
        parts.append(payload)
        self._chunk_len += _MSG_HEADER_SIZE + len(payload)
        if self._chunk_len >= self._chunk_size or self._chunk_too_old():
            self._finish_chunk()

    def _chunk_too_old(self) -> bool:
        return (
            self._chunk_seconds is not None
            and time.monotonic() - self._chunk_opened > self._chunk_seconds
        )

    # -- metadata ------------------------------------------------------------------------------

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write an MCAP metadata record ``name`` with string keys and values."""
        with self._lock:
            self._check_open()
            rec = _record(OP_METADATA, _str(name) + _str_map(data))
            offset = self._pos
            self._write(rec)
            self._file.flush()
            self._metadata_count += 1
            self._metadata_indexes.append(
                _record(OP_METADATA_INDEX, _U64.pack(offset) + _U64.pack(len(rec)) + _str(name))
            )

    # -- chunks --------------------------------------------------------------------------------

    def _new_chunk(self) -> None:
        self._chunk_parts: list[Any] = []
        self._chunk_len = 0
        self._chunk_messages: dict[int, tuple[array, array]] = {}
        self._chunk_opened = time.monotonic()

    def _add_to_chunk(self, record: bytes) -> None:
        self._chunk_parts.append(record)
        self._chunk_len += len(record)

    def _write(self, data: bytes) -> None:
        self._file.write(data)
        self._pos += len(data)

    def _finish_chunk(self) -> None:
        """Compress the open chunk, write it (and its message indexes) and flush the file."""
        if not self._chunk_messages:
            if self._chunk_parts:  # only schema/channel records: keep them for the next chunk
                self._chunk_opened = time.monotonic()
            return
        records = b"".join(self._chunk_parts)
        messages = self._chunk_messages
        start = min(min(times) for times, _ in messages.values())
        end = max(max(times) for times, _ in messages.values())
        if self._compressor is not None:
            compression, data = "zstd", self._compressor.compress(records)
        else:
            compression, data = "", records
        head = (
            _CHUNK_HEAD.pack(start, end, len(records), zlib.crc32(records))
            + _str(compression)
            + _U64.pack(len(data))
        )
        chunk_offset = self._pos
        self._write(_REC.pack(OP_CHUNK, len(head) + len(data)) + head)
        self._write(data)
        chunk_length = self._pos - chunk_offset
        index_offsets = []
        index_start = self._pos
        count = 0
        for channel_id in sorted(messages):
            times, offsets = messages[channel_id]
            count += len(times)
            self._channel_counts[channel_id] += len(times)
            if self._message_index:
                pairs = array("Q", bytes(16 * len(times)))
                pairs[0::2] = times
                pairs[1::2] = offsets
                if struct.pack("=H", 1) != _U16.pack(1):  # pragma: no cover - big-endian host
                    pairs.byteswap()
                index_offsets.append((channel_id, self._pos))
                self._write(
                    _record(
                        OP_MESSAGE_INDEX,
                        _U16.pack(channel_id) + _bytes32(pairs.tobytes()),
                    )
                )
        index_length = self._pos - index_start
        offsets_map = b"".join(_U16.pack(c) + _U64.pack(o) for c, o in index_offsets)
        self._chunk_indexes.append(
            _record(
                OP_CHUNK_INDEX,
                _U64.pack(start)
                + _U64.pack(end)
                + _U64.pack(chunk_offset)
                + _U64.pack(chunk_length)
                + _U32.pack(len(offsets_map))
                + offsets_map
                + _U64.pack(index_length)
                + _str(compression)
                + _U64.pack(len(data))
                + _U64.pack(len(records)),
            )
        )
        self._chunk_count += 1
        self._message_count += count
        if self._start_time is None or start < self._start_time:
            self._start_time = start
        self._end_time = max(self._end_time, end)
        self._new_chunk()
        self._file.flush()  # a finished chunk must survive a killed process

    def flush(self) -> None:
        """Finish the open chunk and hand everything to the OS."""
        with self._lock:
            if not self._closed:
                self._flush_batch()
                self._finish_chunk()
                self._file.flush()

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.name}: MCAP log is closed")

    # -- closing -------------------------------------------------------------------------------

    def close(self) -> None:
        """Finish the last chunk, write the summary and footer, close the file. Idempotent."""
        with self._lock:
            if self._closed:
                return
            try:
                self._flush_batch()
            finally:
                self._closed = True
            try:
                self._finish_chunk_on_close()
                self._write_summary()
                self._file.flush()
            finally:
                if self._own_file:
                    self._file.close()

    def _finish_chunk_on_close(self) -> None:
        if self._chunk_messages:
            self._finish_chunk()
        elif self._chunk_parts:
            # channels without messages: write them outside any chunk
            for part in self._chunk_parts:
                self._write(part)
            self._new_chunk()

    def _write_summary(self) -> None:
        self._write(_record(OP_DATA_END, _U32.pack(0)))
        summary_start = self._pos
        groups: list[tuple[int, list[bytes]]] = [
            (OP_SCHEMA, self._schema_records),
            (OP_CHANNEL, self._channel_records),
        ]
        counts = b"".join(
            _U16.pack(c) + _U64.pack(n) for c, n in sorted(self._channel_counts.items())
        )
        statistics = _record(
            OP_STATISTICS,
            _U64.pack(self._message_count)
            + _U16.pack(len(self._schemas))
            + _U32.pack(len(self._channels))
            + _U32.pack(0)  # attachments
            + _U32.pack(self._metadata_count)
            + _U32.pack(self._chunk_count)
            + _U64.pack(self._start_time or 0)
            + _U64.pack(self._end_time)
            + _U32.pack(len(counts))
            + counts,
        )
        groups.append((OP_STATISTICS, [statistics]))
        groups.append((OP_CHUNK_INDEX, self._chunk_indexes))
        groups.append((OP_METADATA_INDEX, self._metadata_indexes))
        summary = bytearray()
        offsets = bytearray()
        for opcode, records in groups:
            if not records:
                continue
            group = b"".join(records)
            offsets += _record(
                OP_SUMMARY_OFFSET,
                bytes([opcode]) + _U64.pack(summary_start + len(summary)) + _U64.pack(len(group)),
            )
            summary += group
        summary_offset_start = summary_start + len(summary)
        summary += offsets
        footer_head = _FOOTER.pack(OP_FOOTER, 20, summary_start, summary_offset_start, 0)[:-4]
        crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self._write(bytes(summary))
        self._write(footer_head + _U32.pack(crc))
        self._write(MAGIC)


class McapWriter(SizedMessageWriter):
    """python-can writer of ``.mcap`` files (our ``bess_hil.CanFrame`` JSON schema).

    ``McapWriter(file, **kwargs)`` like python-can's own writers; ``file`` is a path or a binary
    file object. Keyword arguments: ``message_index`` (default ``False``: about 16 bytes per
    frame smaller; pass ``True`` for files Foxglove opens), ``frames_per_message`` (default 1;
    e.g. 256 for the compact ``bess_hil.CanFrameBatch`` form), ``chunk_size``, ``chunk_seconds``,
    ``compression_level``; python-can's generic ones are accepted and ignored, ``append=True``
    is refused (an MCAP file cannot be appended to).
    """

    def __init__(self, file: Any, **kwargs: Any) -> None:
        if kwargs.get("append"):
            raise ValueError("appending to an MCAP file is not supported")
        options = {
            key: kwargs[key]
            for key in (
                "chunk_size",
                "chunk_seconds",
                "compression_level",
                "message_index",
                "frames_per_message",
            )
            if key in kwargs
        }
        options.setdefault("message_index", False)
        self.log = McapLog(file, **options)
        self.file = self.log  # python-can convention: writers have a ``file`` attribute

    def on_message_received(self, msg: can.Message) -> None:
        self.log.write_frame(msg)

    def file_size(self) -> int:
        return self.log.file_size()

    def stop(self) -> None:
        self.log.close()


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


class _Channel:
    __slots__ = ("id", "topic", "encoding", "schema_id", "metadata", "decode")

    def __init__(self, cid: int, topic: str, encoding: str, schema_id: int, metadata: dict) -> None:
        self.id = cid
        self.topic = topic
        self.encoding = encoding
        self.schema_id = schema_id
        self.metadata = metadata
        self.decode: Callable[[bytes, int], Any] | None = None


def _read_str(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    if pos + n > len(buf):
        raise ValueError("string runs past its record")
    return buf[pos : pos + n].decode("utf-8"), pos + n


def _read_str_map(buf: bytes, pos: int) -> tuple[dict[str, str], int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    end = pos + n
    out: dict[str, str] = {}
    while pos < end:
        key, pos = _read_str(buf, pos)
        value, pos = _read_str(buf, pos)
        out[key] = value
    return out, end


class _McapFile:
    """Sequential reader of the records of an MCAP file, tolerant of a missing end.

    ``truncated`` is set when the file does not end with a footer and magic, or when a record or
    chunk is cut short or damaged; reading stops there, after everything before it.
    """

    def __init__(self, file: Any) -> None:
        if isinstance(file, (str, os.PathLike)):
            self.name = os.fspath(file)
            try:
                self._file: IO[bytes] = open(self.name, "rb")  # noqa: SIM115 - closed in close()
            except FileNotFoundError:
                raise LogFileError(f"{self.name}: no such file") from None
            except OSError as exc:
                raise LogFileError(f"{self.name}: cannot read: {exc.strerror or exc}") from None
            self._own = True
        else:
            self.name = getattr(file, "name", "<stream>")
            self._file = file
            self._own = False
        self.truncated = False
        self.damaged = False
        self.problem: str | None = None
        self.metadata: dict[str, dict[str, str]] = {}
        self.header: tuple[str, str] | None = None
        self.channels: dict[int, _Channel] = {}
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.batched = False  # a channel of bess_hil.CanFrameBatch messages was bound
        self._decompressor = zstandard.ZstdDecompressor() if zstandard is not None else None
        try:
            magic = self._file.read(8)
        except OSError as exc:
            self.close()
            raise LogFileError(f"{self.name}: cannot read: {exc}") from None
        if magic != MAGIC:
            self.close()
            what = "empty file" if not magic else "bad magic bytes"
            raise LogFileError(f"{self.name}: not an MCAP file ({what})")
        self._size: int | None = None
        self._chunk_starts: list[int] | None = None
        if self._file.seekable():
            self._file.seek(0, io.SEEK_END)
            self._size = self._file.tell()
            self._check_end()
            self._scan_chunks()
            self._file.seek(8)

    def close(self) -> None:
        if self._own:
            self._file.close()

    def _check_end(self) -> None:
        """Is the file finished (footer and closing magic)? Sets ``truncated`` if not."""
        assert self._size is not None
        if self._size < 8 + _FOOTER_SIZE + 8:
            self._mark_truncated("no footer")
            return
        self._file.seek(self._size - _FOOTER_SIZE - 8)
        tail = self._file.read(_FOOTER_SIZE + 8)
        if tail[-8:] != MAGIC or tail[0] != OP_FOOTER or _U64.unpack_from(tail, 1)[0] != 20:
            self._mark_truncated("no footer")

    def _mark_truncated(self, why: str) -> None:
        if not self.truncated:
            self.truncated = True
            self.problem = why

    def mark_damaged(self, why: str) -> None:
        """A chunk could not be read: treat the file as truncated there."""
        self.damaged = True
        self._mark_truncated(why)

    def _scan_chunks(self) -> None:
        """First pass over the record headers: start time of every chunk (for ordering)."""
        starts: list[int] = []
        pos = 8
        size = self._size or 0
        f = self._file
        while pos + 9 <= size:
            f.seek(pos)
            head = f.read(9 + 8)
            if len(head) < 9:
                break
            opcode, length = _REC.unpack_from(head)
            if opcode in (OP_DATA_END, OP_FOOTER):
                break
            if opcode == OP_CHUNK and len(head) >= 17 and pos + 9 + length <= size:
                starts.append(_U64.unpack_from(head, 9)[0])
            pos += 9 + length
        self._chunk_starts = starts

    def chunk_bounds(self) -> list[float]:
        """For chunk k: the earliest start time of chunks k+1, k+2, ... (inf past the last)."""
        starts = self._chunk_starts
        if starts is None:
            return []
        bounds = [math.inf] * len(starts)
        low = math.inf
        for k in range(len(starts) - 1, -1, -1):
            bounds[k] = low
            low = min(low, starts[k])
        return bounds

    def records(self) -> Iterator[tuple[int, bytes | None]]:
        """Top-level records as (opcode, body); chunk bodies are returned decompressed as
        their records (opcode ``OP_CHUNK``). Stops at the data end, footer or truncation."""
        f = self._file
        size = self._size
        pos = 8
        while True:
            head = f.read(9)
            if not head:
                self._mark_truncated("file ends without footer")
                return
            if len(head) < 9:
                self._mark_truncated("file ends inside a record header")
                return
            opcode, length = _REC.unpack(head)
            if size is not None and pos + 9 + length > size:
                self._mark_truncated("file ends inside a record")
                return
            pos += 9 + length
            if opcode in (OP_DATA_END, OP_FOOTER):
                return
            if opcode in (OP_CHUNK, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_METADATA, OP_HEADER):
                body = f.read(length)
                if len(body) < length:
                    self._mark_truncated("file ends inside a record")
                    return
                if opcode == OP_CHUNK:
                    records = self._decompress_chunk(body)
                    if records is None:
                        return
                    yield OP_CHUNK, records
                else:
                    yield opcode, body
            elif f.seekable():
                f.seek(length, io.SEEK_CUR)
            else:  # skip by reading
                if len(f.read(length)) < length:
                    self._mark_truncated("file ends inside a record")
                    return

    def _decompress_chunk(self, body: bytes) -> bytes | None:
        try:
            _start, _end, usize, crc = _CHUNK_HEAD.unpack_from(body)
            compression, pos = _read_str(body, _CHUNK_HEAD.size)
            (clen,) = _U64.unpack_from(body, pos)
            pos += 8
            data = body[pos : pos + clen]
            if len(data) != clen:
                raise ValueError("chunk data cut short")
            if compression == "":
                records = data
            elif compression == "zstd":
                if self._decompressor is None:  # pragma: no cover
                    raise ValueError("zstandard is not installed")
                records = self._decompressor.decompress(data, max_output_size=usize)
            elif compression == "lz4":
                import lz4.frame  # optional

                records = lz4.frame.decompress(data)
            else:
                raise ValueError(f"unknown chunk compression {compression!r}")
            if len(records) != usize or (crc and zlib.crc32(records) != crc):
                raise ValueError("chunk checksum mismatch")
        except Exception as exc:  # noqa: BLE001 - any damage ends the readable part
            self.mark_damaged(f"damaged chunk: {exc}")
            return None
        return records

    def parse_schema(self, body: bytes) -> None:
        (sid,) = _U16.unpack_from(body)
        name, pos = _read_str(body, 2)
        encoding, pos = _read_str(body, pos)
        (n,) = _U32.unpack_from(body, pos)
        self.schemas[sid] = (name, encoding, body[pos + 4 : pos + 4 + n])

    def parse_channel(self, body: bytes) -> _Channel:
        cid, schema_id = struct.unpack_from("<HH", body)
        topic, pos = _read_str(body, 4)
        encoding, pos = _read_str(body, pos)
        metadata, _ = _read_str_map(body, pos)
        channel = _Channel(cid, topic, encoding, schema_id, metadata)
        self.channels[cid] = channel
        return channel

    def parse_metadata(self, body: bytes) -> None:
        name, pos = _read_str(body, 0)
        data, _ = _read_str_map(body, pos)
        self.metadata[name] = data


def _parse_records(
    mf: _McapFile,
    data: bytes,
    decoders: dict[int, Any],
    bind: Callable[[_Channel], Any],
    times: list[int],
    objs: list[Any],
) -> bool:
    """Decode the records of one chunk into ``times``/``objs``; return whether in time order.

    ``decoders[channel id]`` is ``None`` (skip), a :class:`_FrameChannel` (CAN frames: our
    layout decoded inline, the hot path of reading bus logs) or a callable
    ``f(payload, log_time) -> object or None``.
    """
    n = len(data)
    pos = 0
    in_order = True
    last = -1
    unpack_msg = _MSG.unpack_from
    unpack_rec = _REC.unpack_from
    find = data.find
    prefixes = _frame_prefixes
    make = _make_message
    b64decode = _b64decode
    append_time = times.append
    append_obj = objs.append
    frame_type = _FrameChannel
    try:
        while pos < n:
            if data[pos] == OP_MESSAGE:
                _, length, cid, _, log_time, _ = unpack_msg(data, pos)
                end = pos + 9 + length
                if end > n:
                    raise ValueError("message runs past its chunk")
                try:
                    decode = decoders[cid]
                except KeyError:
                    channel = mf.channels.get(cid)
                    decode = decoders[cid] = None if channel is None else bind(channel)
                if decode is None:
                    pos = end
                    continue
                if type(decode) is frame_type:
                    # our layout: {"channel":..,<flags>,"dlc":N,"arbitration_id":N,
                    # "timestamp":X,"data":"B64"}; the part before "timestamp" is cached
                    obj = None
                    s = pos + _MSG_HEADER_SIZE
                    j = find(b',"timestamp":', s, end)
                    k = find(b',"data":"', j, end)
                    if j > 0 and k > 0 and data[end - 1] == 125 and data[end - 2] == 34:
                        head = prefixes.get(data[s:j])
                        if head is None:
                            head = _frame_prefix(data[s:j])
                        if head is not None:
                            chv, ext, rtr, err, fd, brs, esi, rx, dlc, aid = head
                            try:
                                obj = make(
                                    float(data[j + 13 : k]),
                                    aid,
                                    ext,
                                    rtr,
                                    err,
                                    chv,
                                    dlc,
                                    b64decode(data[k + 9 : end - 2]),
                                    fd,
                                    rx,
                                    brs,
                                    esi,
                                )
                            except (ValueError, binascii.Error):
                                obj = None
                    if obj is None:
                        obj = decode.slow(data[pos + _MSG_HEADER_SIZE : end], log_time)
                else:
                    obj = decode(data[pos + _MSG_HEADER_SIZE : end], log_time)
                if obj is not None:
                    if log_time < last:
                        in_order = False
                    last = log_time
                    append_time(log_time)
                    append_obj(obj)
            else:
                opcode, length = unpack_rec(data, pos)
                end = pos + 9 + length
                if end > n:
                    raise ValueError("record runs past its chunk")
                if opcode == OP_CHANNEL:
                    channel = mf.parse_channel(data[pos + 9 : end])
                    decoders[channel.id] = bind(channel)
                elif opcode == OP_SCHEMA:
                    mf.parse_schema(data[pos + 9 : end])
            pos = end
    except (struct.error, ValueError, UnicodeDecodeError) as exc:
        mf.mark_damaged(f"damaged chunk: {exc}")
    return in_order


def _iter_messages(
    mf: _McapFile, bind: Callable[[_Channel], Any], on_end: Callable[[], None]
) -> Iterator[Any]:
    """Decoded messages of an MCAP file in log-time order (file order among equal times).

    ``bind(channel)`` returns the decoder of a channel's messages (see :func:`_parse_records`)
    or ``None`` to skip them. Chunks are decoded in file order; their messages are merged by log
    time using the chunk start times of the first pass, so out-of-order chunks come out right.
    ``on_end()`` runs once the messages are exhausted (or the iterator is discarded).
    The messages are produced a chunk at a time and handed out by ``itertools.chain``.
    """
    return itertools.chain.from_iterable(_iter_batches(mf, bind, on_end))


def _iter_batches(
    mf: _McapFile, bind: Callable[[_Channel], Any], on_end: Callable[[], None]
) -> Iterator[list[Any]]:
    """Lists of messages in log-time order, one per chunk (see :func:`_iter_messages`)."""
    try:
        for batch in _iter_batches_of(mf, bind):
            if mf.batched:
                flat: list[Any] = []
                for obj in batch:
                    if type(obj) is _Frames:
                        flat.extend(obj)
                    else:
                        flat.append(obj)
                batch = flat
            yield batch
    finally:
        on_end()


def _iter_batches_of(mf: _McapFile, bind: Callable[[_Channel], Any]) -> Iterator[list[Any]]:
    bounds = mf.chunk_bounds()
    heap: list[tuple[int, int, Any]] = []
    seq = 0
    k = -1
    decoders: dict[int, Any] = {}
    for opcode, body in mf.records():
        if opcode == OP_CHUNK:
            k += 1
            times: list[int] = []
            objs: list[Any] = []
            if not _parse_records(mf, body, decoders, bind, times, objs):
                order = sorted(range(len(times)), key=times.__getitem__)
                times = [times[i] for i in order]
                objs = [objs[i] for i in order]
            bound = bounds[k] if k < len(bounds) else math.inf
            if not heap and (not times or times[-1] <= bound):
                yield objs
            else:
                for log_time, obj in zip(times, objs, strict=True):
                    heapq.heappush(heap, (log_time, seq, obj))
                    seq += 1
                ready = []
                while heap and heap[0][0] <= bound:
                    ready.append(heapq.heappop(heap)[2])
                yield ready
            if mf.damaged:
                break
        elif opcode == OP_MESSAGE:  # a message outside chunks (unchunked files)
            times = []
            objs = []
            _parse_records(mf, _REC.pack(OP_MESSAGE, len(body)) + body, decoders, bind, times, objs)
            ready = []
            while heap:
                ready.append(heapq.heappop(heap)[2])
            yield ready + objs
        elif opcode == OP_CHANNEL:
            channel = mf.parse_channel(body)
            decoders[channel.id] = bind(channel)
        elif opcode == OP_SCHEMA:
            mf.parse_schema(body)
        elif opcode == OP_METADATA:
            mf.parse_metadata(body)
        elif opcode == OP_HEADER:
            profile, pos = _read_str(body, 0)
            library, _ = _read_str(body, pos)
            mf.header = (profile, library)
    ready = []
    while heap:
        ready.append(heapq.heappop(heap)[2])
    yield ready


#: Decoded frame prefixes (the JSON text before ``,"timestamp":``) ->
#: (channel, ext, rtr, err, fd, brs, esi, rx, dlc, arbitration_id): one per frame identifier
#: and channel in a file, so a few hundred.
_frame_prefixes: dict[bytes, tuple[Any, ...]] = {}
_MAX_PREFIXES = 1 << 14

_PREFIX_KEYS = frozenset(("channel", *_FLAG_NAMES, "dlc", "arbitration_id"))


def _frame_prefix(raw: bytes) -> tuple[Any, ...] | None:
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
    if len(_frame_prefixes) < _MAX_PREFIXES:
        _frame_prefixes[raw] = head
    return head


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


_make_message = _message_factory()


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


class _FrameChannel:
    """Decoder of the frames of one ``/can/<name>`` channel: our layout is decoded inline by
    :func:`_parse_records`; :meth:`slow` takes any other JSON object with the same fields."""

    __slots__ = ("default_channel", "topic")

    def __init__(self, channel: _Channel) -> None:
        self.topic = channel.topic
        self.default_channel = channel.topic[len(CAN_TOPIC_PREFIX) :] or None

    def slow(self, payload: bytes, log_time: int) -> can.Message | None:
        try:
            d = json.loads(payload)
            if not isinstance(d, dict):
                raise ValueError("not a JSON object")
            return _frame_from_dict(d, self.default_channel, log_time)
        except (ValueError, TypeError, binascii.Error) as exc:
            LOG.warning("%s: skipping a frame that is not a bess_hil.CanFrame: %s", self.topic, exc)
            return None


class _Frames(list):
    """The frames of one ``bess_hil.CanFrameBatch`` message (flattened by the reader)."""

    __slots__ = ()


class _BatchChannel:
    """Decoder of a ``/can/<name>`` channel of ``bess_hil.CanFrameBatch`` messages."""

    __slots__ = ("default_channel", "topic")

    def __init__(self, channel: _Channel) -> None:
        self.topic = channel.topic
        self.default_channel = channel.topic[len(CAN_TOPIC_PREFIX) :] or None

    def __call__(self, payload: bytes, log_time: int) -> _Frames | None:
        try:
            d = json.loads(payload)
            ids = d["arbitration_id"]
            masks = d["flags"]
            dlcs = d["dlc"]
            deltas = d["dt_ns"]
            sizes = d.get("size") or dlcs
            data = _b64decode(d["data"].encode("ascii"))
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
            channel = d["channel"] if "channel" in d else self.default_channel
            make = _make_message
            flags = _MASK_TO_FLAGS
            out = _Frames()
            append = out.append
            pos = 0
            for ts, aid, mask, dlc, size in zip(stamps, ids, masks, dlcs, sizes):
                ext, rtr, err, fd, brs, esi, rx = flags[mask]
                append(
                    make(
                        float(ts),
                        aid,
                        ext,
                        rtr,
                        err,
                        channel,
                        dlc,
                        data[pos : pos + size],
                        fd,
                        rx,
                        brs,
                        esi,
                    )
                )
                pos += size
            return out
        except (ValueError, TypeError, KeyError, IndexError, AttributeError, binascii.Error) as exc:
            LOG.warning(
                "%s: skipping a message that is not a bess_hil.CanFrameBatch: %s", self.topic, exc
            )
            return None


class McapReader(MessageReader):
    """python-can reader of ``.mcap`` files: the frames of all ``/can/...`` topics.

    Yields :class:`can.Message` in log-time order with their channel restored. A file without
    summary or footer (writer killed) is read up to its last finished chunk; then ``truncated``
    is ``True`` and ``problem`` says why. A file that is not MCAP raises
    :class:`~bms_node.errors.LogFileError`. ``metadata`` holds the metadata records read so far.

    :param file: path or binary file object.
    :param channels: only these bus channels (names as in the topic), or all when ``None``.
    """

    def __init__(self, file: Any, channels: Any = None, **kwargs: Any) -> None:
        self._mcap = _McapFile(file)
        self.name = self._mcap.name
        self.file = self._mcap._file
        if isinstance(channels, str):
            channels = [channels]
        self._wanted = None if channels is None else {str(c) for c in channels}

    @property
    def truncated(self) -> bool:
        return self._mcap.truncated

    @property
    def problem(self) -> str | None:
        return self._mcap.problem

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        return self._mcap.metadata

    def _bind(self, channel: _Channel) -> Callable[[bytes, int], Any] | None:
        if not channel.topic.startswith(CAN_TOPIC_PREFIX) or channel.encoding != "json":
            return None
        if self._wanted is not None and channel.topic[len(CAN_TOPIC_PREFIX) :] not in self._wanted:
            return None
        schema = self._mcap.schemas.get(channel.schema_id)
        if schema is not None and schema[0] == CAN_FRAME_BATCH_SCHEMA_NAME:
            self._mcap.batched = True
            return _BatchChannel(channel)
        return _FrameChannel(channel)

    def __iter__(self) -> Iterator[can.Message]:
        return _iter_messages(self._mcap, self._bind, self._at_end)

    def _at_end(self) -> None:
        if self._mcap.truncated:
            LOG.warning("%s: MCAP file is truncated (%s)", self.name, self._mcap.problem)
        self.stop()

    def stop(self) -> None:
        self._mcap.close()


def iter_json(
    path: str | os.PathLike[str] | BinaryIO,
    topics: str | list[str] | set[str] | tuple[str, ...] | None = None,
) -> Iterator[tuple[str, int, Any]]:
    """Yield ``(topic, log_time_ns, decoded JSON)`` for the JSON messages of an MCAP file.

    ``topics``: a topic or collection of topics to keep (all JSON topics when ``None``). Messages
    come in log-time order; a truncated file ends at its last finished chunk (with a warning).
    """
    wanted = {topics} if isinstance(topics, str) else (None if topics is None else set(topics))
    mf = _McapFile(path)

    def bind(channel: _Channel) -> Callable[[bytes, int], Any] | None:
        if channel.encoding != "json" or (wanted is not None and channel.topic not in wanted):
            return None
        topic = channel.topic

        def decode(payload: bytes, log_time: int) -> tuple[str, int, Any] | None:
            try:
                return topic, log_time, json.loads(payload)
            except ValueError:
                LOG.warning("%s: skipping a message that is not JSON", topic)
                return None

        return decode

    def at_end() -> None:
        if mf.truncated:
            LOG.warning("%s: MCAP file is truncated (%s)", mf.name, mf.problem)
        mf.close()

    return _iter_messages(mf, bind, at_end)
