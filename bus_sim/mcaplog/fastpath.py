"""Adding a message to the open chunk of an ``mcap`` :class:`~mcap.writer.Writer`, cheaply.

A bess-hil log adds two messages per CAN frame (the frame and its decoded signals), so in real
time the simulator spends a large share of each tick in ``Writer.add_message``: it builds a
``Message`` record object, then writes it field by field through the library's record builder
(one ``struct.pack`` and one buffer write per field, a seek back for the length). The record
is 31 bytes and the payload: :func:`message_appender` returns a function that does what
``Writer.add_message`` does for a chunked writer whose chunks :class:`McapLog` closes itself
(bus_sim/mcaplog/writer.py: the library's own chunk limit is out of reach) with one
``struct.pack``: the same statistics, the same chunk start and end times, the same message
index entry, the same record bytes. The file is byte for byte the one the library writes
(tests/test_mcap_fastpath.py).

It reads the writer's private state (``mcap`` 1.x: ``Writer.__statistics`` and
``Writer.__chunk_builder``, a ``ChunkBuilder`` whose ``record_writer`` holds a ``BytesIO``).
When that state is not what it expects (another ``mcap`` release), the library's
``add_message`` is used instead: slower, never wrong.
"""

from __future__ import annotations

import io
import struct
from collections.abc import Callable

from mcap.records import MessageIndex
from mcap.writer import Writer

#: Opcode of an MCAP Message record.
_MESSAGE = 0x05
#: opcode, record length, channel id, sequence, log time, publish time (little-endian).
_HEADER = struct.Struct("<BQHIQQ")
#: Record length besides the payload: channel id (2), sequence (4), log and publish time (8 + 8).
_FIELDS = 22

#: ``append(channel_id, log_time_ns, payload, publish_time_ns)``
Appender = Callable[[int, int, bytes, int], None]


def message_appender(writer: Writer) -> Appender:
    """The fast way to add a message to ``writer`` (started, chunked), or the library's."""
    fast = _fast_appender(writer)
    if fast is not None:
        return fast

    def library(channel_id: int, log_time: int, payload: bytes, publish_time: int) -> None:
        writer.add_message(channel_id, log_time, payload, publish_time)

    return library


def is_fast(append: Appender) -> bool:
    """Whether ``append`` is the fast path (tests, benchmarks)."""
    return getattr(append, "fast", False)


def _fast_appender(writer: Writer) -> Appender | None:
    stats = getattr(writer, "_Writer__statistics", None)
    chunk = getattr(writer, "_Writer__chunk_builder", None)
    records = getattr(chunk, "record_writer", None)
    needed = ("message_count", "message_start_time", "message_end_time", "channel_message_counts")
    if stats is None or chunk is None or not all(hasattr(stats, a) for a in needed):
        return None
    if not all(hasattr(chunk, a) for a in ("num_messages", "message_indices")):
        return None
    if not isinstance(getattr(records, "_buffer", None), io.BytesIO):
        return None
    assert records is not None  # a BytesIO's holder, checked above
    counts = stats.channel_message_counts
    indices = chunk.message_indices
    pack = _HEADER.pack

    def append(channel_id: int, log_time: int, payload: bytes, publish_time: int) -> None:
        # the file's statistics (Writer.add_message)
        if stats.message_count == 0 or log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        counts[channel_id] += 1
        stats.message_count += 1
        # the chunk (ChunkBuilder.add_message): times, message index, the record
        if chunk.num_messages == 0 or log_time < chunk.message_start_time:
            chunk.message_start_time = log_time
        if log_time > chunk.message_end_time:
            chunk.message_end_time = log_time
        buffer = records._buffer  # a new BytesIO after each chunk: looked up every time
        index = indices.get(channel_id)
        if index is None:
            index = indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        index.records.append((log_time, buffer.tell()))
        chunk.num_messages += 1
        buffer.write(pack(_MESSAGE, _FIELDS + len(payload), channel_id, 0, log_time, publish_time))
        buffer.write(payload)

    append.fast = True  # type: ignore[attr-defined]
    return append


__all__ = ["Appender", "is_fast", "message_appender"]
