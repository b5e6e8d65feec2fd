"""Writing bess-hil MCAP files with the ``mcap`` package's :class:`mcap.writer.Writer`.

The library writes the records (header, zstd chunks with CRCs, message indexes, chunk and
metadata indexes, attachments, statistics, summary, footer); :class:`McapLog` adds our CAN
schemas, JSON topics, thread safety and the chunking rule of a bus logger: a chunk is closed
when it holds ``chunk_size`` bytes of records or is ``chunk_seconds`` old, and the file is
flushed to the OS at once, so a killed process leaves every finished chunk readable.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import threading
import time
from collections.abc import Mapping
from typing import IO, Any, BinaryIO

import can
from mcap.writer import CompressionType, IndexType, Writer

from bus_sim.mcaplog.codec import channel_json, dumps, encode_batch, encode_frame, frame_flags
from bus_sim.mcaplog.fastpath import message_appender
from bus_sim.mcaplog.schema import (
    CAN_FRAME_BATCH_SCHEMA,
    CAN_FRAME_BATCH_SCHEMA_NAME,
    CAN_FRAME_SCHEMA,
    CAN_FRAME_SCHEMA_NAME,
    frame_topic,
)
from bus_sim.mcaplog.tap import Tap
from bus_sim.outpath import check_output_path, partial_path
from dbc.errors import LogFileError

#: A chunk is closed once its uncompressed records reach this many bytes (about 2000 classic
#: frames): large enough for zstd to compress well, small enough that a killed run loses little.
DEFAULT_CHUNK_SIZE = 512 * 1024

#: ... or once it is this many seconds (wall clock) old, so that slow topics reach the disk too
#: (checked on each write: a chunk is closed by the first message after the deadline).
DEFAULT_CHUNK_SECONDS = 1.0

#: Bytes of an MCAP message record besides its payload (opcode, length, channel, sequence, times).
_MESSAGE_OVERHEAD = 31

#: The library closes chunks by size on its own; ours are closed by :class:`McapLog` (which also
#: flushes the file), so the library's limit is set out of reach.
_NEVER = 1 << 62


class McapLog:
    """An MCAP file being written: JSON channels, CAN frames, metadata, attachments.

    :param file: path, or a binary file object opened for writing (not closed by :meth:`close`).
    :param chunk_size: close a chunk at this many bytes of uncompressed records.
    :param chunk_seconds: ... or when it is this old (wall clock); ``None`` for size only.
    :param compression_level: ``0`` for uncompressed chunks; any other value: zstd (at the
        ``mcap`` library's level).
    :param profile: the ``profile`` field of the MCAP header.
    :param library: the ``library`` field of the MCAP header (default ``bess-hil <version>``).
    :param frames_per_message: ``1`` (default): one ``bess_hil.CanFrame`` message per frame.
        More: up to this many consecutive frames of a channel per ``bess_hil.CanFrameBatch``
        message (the compact form; a batch is also closed when the channel changes or it is
        ``chunk_seconds`` old, and by :meth:`flush` and :meth:`close`).

    :param atomic: with a path: write to :func:`partial_path` next to it and rename that to
        the path when :meth:`close` finishes a good file, so an existing file at the path is
        left untouched until then. A log closed with ``failed=True`` (or while an exception is
        raised) is not renamed: what it holds is kept at :attr:`kept` (``None`` when it holds
        no message, then the partial file is removed).
    :param tap: a :class:`bus_sim.mcaplog.tap.Tap` handed every channel and message as written
        (a live view); ``None`` (default): none.

    Every file has message indexes (Foxglove's indexed reader needs them). Thread-safe.
    :meth:`close` always finishes the file (summary, footer, magic), also after an exception or
    Ctrl-C when used as ``with McapLog(path) as log: ...``. A failed write (a full disk) raises
    :class:`dbc.errors.LogFileError` naming the file and the reason.
    """

    def __init__(
        self,
        file: str | os.PathLike[str] | BinaryIO,
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        chunk_seconds: float | None = DEFAULT_CHUNK_SECONDS,
        compression_level: int = 1,
        profile: str = "",
        library: str | None = None,
        frames_per_message: int = 1,
        atomic: bool = False,
        tap: Tap | None = None,
    ) -> None:
        self._tap = tap
        if int(frames_per_message) < 1:
            raise ValueError(f"frames_per_message {frames_per_message}: must be at least 1")
        self._per_message = int(frames_per_message)
        if self._per_message > 1:
            self.write_frame = self._write_frame_batched  # type: ignore[method-assign]
        self._batch: tuple[list[Any], list[int], list[int], list[Any], list[Any]] = (
            [], [], [], [], []
        )  # fmt: skip
        self._batch_key: Any = None
        self._batch_opened = 0.0
        self.target: str | None = None  # atomic: the path the finished file is renamed to
        self.kept: str | None = None  # atomic, failed: where what was written is kept
        self._ok = True  # False once a write failed (the file cannot be finished)
        if isinstance(file, (str, os.PathLike)):
            self.name = os.fspath(file)
            if atomic:
                self.target = self.name
                check_output_path(self.name)
                self.name = partial_path(self.name)
            try:
                self._file: IO[bytes] = open(self.name, "wb")  # noqa: SIM115 - closed in close()
            except OSError as exc:
                shown = self.target or self.name
                raise LogFileError(f"{shown}: cannot write: {exc.strerror or exc}") from exc
            self._own_file = True
        else:
            self.name = getattr(file, "name", "<stream>")
            self._file = file
            self._own_file = False
        self._lock = threading.Lock()
        self._closed = True  # until the header is written
        self._chunk_size = int(chunk_size)
        self._chunk_seconds = chunk_seconds
        self._writer = Writer(
            self._file,
            chunk_size=_NEVER,
            compression=CompressionType.ZSTD if compression_level else CompressionType.NONE,
            index_types=IndexType.ALL,
            enable_crcs=True,
        )
        self._schemas: dict[tuple[str, bytes], int] = {}
        self._channels: dict[str, int] = {}
        self._channel_ids: set[int] = set()
        self._frame_channels: dict[Any, tuple[int, bytes]] = {}
        self._message_count = 0
        self._chunk_bytes = 0
        self._chunk_opened = time.monotonic()
        from bus_sim import __version__

        with self._io():
            self._writer.start(profile=profile, library=library or f"bess-hil {__version__}")
            self._file.flush()
        # a message goes into the open chunk (memory only: the file is written when a chunk
        # closes, in _finish_chunk); bus_sim/mcaplog/fastpath.py, the library's bytes
        self._append = message_appender(self._writer)
        self._closed = False

    @contextlib.contextmanager
    def _io(self):
        """Turn a failed write (ENOSPC, EIO, ...) into one-line :class:`LogFileError`."""
        try:
            yield
        except OSError as exc:
            self._ok = False
            where = self.target or self.name
            raise LogFileError(f"{where}: cannot write: {exc.strerror or exc}") from exc

    # -- context manager -----------------------------------------------------------------------

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __del__(self) -> None:  # last resort: a forgotten log still gets its summary
        try:
            if not self._closed:
                self.close(failed=self.target is not None)  # never rename an unfinished run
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
        return self._file.tell() + self._chunk_bytes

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
        name, data = "", b""
        if json_schema is not None:
            data = json.dumps(json_schema, separators=(",", ":"), sort_keys=True).encode()
            name = schema_name or str(json_schema.get("title", topic))
            schema_id = self._schemas.get((name, data), 0)
            if not schema_id:
                schema_id = self._writer.register_schema(name, "jsonschema", data)
                self._schemas[(name, data)] = schema_id
        if len(self._channels) >= 0xFFFF:
            raise ValueError("an MCAP file holds at most 65535 channels")
        channel_id = self._writer.register_channel(topic, "json", schema_id, dict(metadata or {}))
        self._channels[topic] = channel_id
        self._channel_ids.add(channel_id)
        if self._tap is not None:
            encoding = "jsonschema" if schema_id else ""
            self._tap.channel(channel_id, topic, "json", name, encoding, data, dict(metadata or {}))
        return channel_id

    def _frame_channel(self, channel: Any) -> tuple[int, bytes]:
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
        entry = (self._add_channel(frame_topic(channel), name, schema, None), channel_json(channel))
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
            if channel_id not in self._channel_ids:
                raise ValueError(f"{self.name}: unknown MCAP channel id {channel_id}")
        else:
            try:
                channel_id = self._channels[topic]
            except KeyError:
                raise ValueError(
                    f"{self.name}: topic {topic!r} has no channel: call add_channel() first"
                ) from None
        payload = obj if isinstance(obj, (bytes, bytearray, memoryview)) else dumps(obj)
        log_time = max(int(log_time_ns), 0)
        publish = log_time if publish_time_ns is None else int(publish_time_ns)
        with self._lock:
            self._add_message(channel_id, log_time, publish, bytes(payload))

    def write_frame(self, msg: can.Message) -> None:
        """Write a CAN frame on ``/can/<channel>`` in the ``bess_hil.CanFrame`` layout."""
        with self._lock:
            try:
                channel_id, text = self._frame_channels[msg.channel]
            except (KeyError, TypeError):
                self._check_open()
                channel_id, text = self._frame_channel(msg.channel)
            payload, log_time = encode_frame(msg, text)
            self._add_message(channel_id, log_time, log_time, payload)

    def _write_frame_batched(self, msg: can.Message) -> None:
        """:meth:`write_frame` with ``frames_per_message`` > 1: collect, write per batch."""
        channel = msg.channel
        flags = frame_flags(msg)
        with self._lock:
            self._check_open()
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
        if not self._batch[0]:
            return
        columns = self._batch
        self._batch = ([], [], [], [], [])
        channel_id, text = self._frame_channel(self._batch_key)
        payload, log_time = encode_batch(text, *columns)
        self._add_message(channel_id, log_time, log_time, payload)

    def _add_message(self, channel_id: int, log_time: int, publish_time: int, payload: bytes):
        # caller holds the lock
        if self._closed:
            raise ValueError(f"{self.name}: MCAP log is closed")
        self._append(channel_id, log_time, payload, publish_time)
        if self._tap is not None:
            self._tap.message(channel_id, log_time, payload)
        self._message_count += 1
        self._chunk_bytes += _MESSAGE_OVERHEAD + len(payload)
        if self._chunk_bytes >= self._chunk_size or (
            self._chunk_seconds is not None
            and time.monotonic() - self._chunk_opened > self._chunk_seconds
        ):
            self._finish_chunk()

    def _finish_chunk(self) -> None:
        """Close the open chunk (the library writes it and its message indexes) and flush."""
        with self._io():
            self._writer.flush()
        self._chunk_bytes = 0
        self._chunk_opened = time.monotonic()

    # -- metadata and attachments --------------------------------------------------------------

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write an MCAP metadata record ``name`` with string keys and values (flushed at once)."""
        with self._lock:
            self._check_open()
            with self._io():
                self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})
                self._file.flush()

    def add_attachment(
        self, name: str, data: bytes, media_type: str = "text/plain", log_time_ns: int = 0
    ) -> None:
        """Write an MCAP attachment (a file: ``name``, its bytes and media type), flushed."""
        with self._lock:
            self._check_open()
            with self._io():
                self._writer.add_attachment(
                    create_time=0,
                    log_time=max(int(log_time_ns), 0),
                    name=name,
                    media_type=media_type,
                    data=bytes(data),
                )
                self._file.flush()

    # -- flushing and closing ------------------------------------------------------------------

    def flush(self) -> None:
        """Finish the open batch and chunk and hand everything to the OS."""
        with self._lock:
            if not self._closed:
                self._flush_batch()
                self._finish_chunk()

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.name}: MCAP log is closed")

    def close(self, failed: bool | None = None) -> None:
        """Finish the last chunk, write the summary and footer, close the file. Idempotent.

        ``failed`` (atomic logs): ``None`` judges by whether an exception is being raised.
        """
        if failed is None:
            failed = sys.exc_info()[1] is not None
        with self._lock:
            if self._closed:
                return
            try:
                if self._ok:
                    self._flush_batch()
            finally:
                self._closed = True
            try:
                if self._ok:
                    with self._io():
                        self._writer.finish()
                        self._file.flush()
            finally:
                if self._own_file:
                    with contextlib.suppress(OSError):
                        self._file.close()
                if self.target is not None:
                    self._settle(self.target, failed or not self._ok)

    def _settle(self, target: str, failed: bool) -> None:
        """Atomic log: rename the good file to ``target``, or keep / remove a failed one."""
        if not failed:
            try:
                os.replace(self.name, target)
            except OSError as exc:
                self.kept = self.name
                raise LogFileError(
                    f"{target}: cannot write: {exc.strerror or exc} "
                    f"(the log is kept in {self.name})"
                ) from exc
            self.name = target
        elif self._message_count:
            self.kept = self.name
        else:
            with contextlib.suppress(OSError):
                os.remove(self.name)
