"""Salvage of damaged MCAP files: read every intact record, skip what is damaged, say what was lost.

A flipped byte, a bad sector or a cut leaves most of a log intact: one damaged chunk must not
cost the others (one flipped byte in the first chunk once made every command reject a log
whose other chunks, 7,373 of its 10,043 messages, were intact). :func:`walk` reads the
records of the data section front to back from the file's bytes:

* a record whose framing (opcode and length) is intact but whose content is not (a chunk that
  fails its CRC or does not decompress, a record cut short inside its length) is skipped; its
  loss is a :class:`Damage` (for a chunk: its byte range, log-time range and message count,
  from the chunk header and the message index records after it when they are readable);
* a record whose framing is damaged (an opcode no MCAP record has, a length past the end)
  starts a resynchronisation: the bytes are scanned for the next record that proves itself
  (a chunk whose CRC and decompression check, an attachment whose CRC checks, the data end);
  the bytes skipped are one :class:`Damage`;
* the end of the data section (DataEnd, Footer) ends the walk; the end of the file before it
  is a cut (``finished`` false).

:class:`bus_sim.mcaplog.reader.McapFile` uses it for files without a usable summary; files
with one are read chunk by chunk through the chunk index, where a damaged chunk is skipped
the same way.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    McapRecord,
    Message,
    MessageIndex,
    Metadata,
    Schema,
)
from mcap.stream_reader import breakup_chunk

_KNOWN = frozenset(int(op) for op in Opcode)
_COMPRESSIONS = ("", "zstd", "lz4")


@dataclass
class Damage:
    """What a reader skipped: ``what`` "chunk" (a whole chunk) or "bytes" (a resync gap)."""

    offset: int  # first byte lost
    length: int  # bytes lost
    what: str = "chunk"
    messages: int | None = None  # messages lost (None: not known)
    start_ns: int | None = None  # log time range of the lost messages (None: not known)
    end_ns: int | None = None
    reason: str = ""

    def describe(self) -> str:
        """One line: where, how much, and what was lost."""
        count = "an unknown number of" if self.messages is None else f"{self.messages:,}"
        when = ""
        if self.start_ns is not None and self.end_ns is not None:
            when = f", log time {self.start_ns / 1e9:.6g}..{self.end_ns / 1e9:.6g} s"
        why = f" ({self.reason})" if self.reason else ""
        return (
            f"{self.what} at byte {self.offset:,} ({self.length:,} bytes){why} skipped: "
            f"{count} messages{when} lost"
        )


@dataclass
class Walk:
    """The records :func:`walk` could read, what it skipped, and whether the data ended."""

    records: list[McapRecord]
    damage: list[Damage]
    finished: bool = False
    cut: str | None = None  # why the walk ended before the data end


def _body(data: bytes, pos: int) -> tuple[int, int] | None:
    """``(opcode, length)`` of the record at ``pos``, or None when the framing is impossible."""
    if pos + 9 > len(data):
        return None
    opcode = data[pos]
    (length,) = struct.unpack_from("<Q", data, pos + 1)
    if opcode not in _KNOWN or pos + 9 + length > len(data):
        return None
    return opcode, length


def _stream(data: bytes, start: int, length: int) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(memoryview(data)[start : start + length]))


def _chunk(data: bytes, pos: int, length: int) -> tuple[Chunk, list[McapRecord]]:
    """The chunk at ``pos`` and its records (raises when it fails any check)."""
    stream = _stream(data, pos + 9, length)
    chunk = Chunk.read(stream)
    if stream.count != length or chunk.compression not in _COMPRESSIONS:
        raise ValueError("chunk length does not match its fields")
    return chunk, breakup_chunk(chunk, validate_crc=True)


def _attachment_ok(data: bytes, pos: int, length: int) -> bool:
    if length < 4:
        return False
    body = memoryview(data)[pos + 9 : pos + 9 + length]
    (crc,) = struct.unpack_from("<I", body, length - 4)
    return crc == 0 or zlib.crc32(body[: length - 4]) == crc


def _read(opcode: int, data: bytes, pos: int, length: int) -> list[McapRecord]:
    """The record(s) at ``pos``: a chunk's inner records, or the record itself."""
    if opcode == Opcode.CHUNK:
        return _chunk(data, pos, length)[1]
    stream = _stream(data, pos + 9, length)
    if opcode == Opcode.MESSAGE:
        return [Message.read(stream, length)]
    if opcode == Opcode.CHANNEL:
        return [Channel.read(stream)]
    if opcode == Opcode.SCHEMA:
        return [Schema.read(stream)]
    if opcode == Opcode.METADATA:
        return [Metadata.read(stream)]
    if opcode == Opcode.ATTACHMENT:
        if not _attachment_ok(data, pos, length):
            raise ValueError("attachment CRC mismatch")
        return [Attachment.read(stream)]
    if opcode == Opcode.MESSAGE_INDEX:
        return [MessageIndex.read(stream)]
    return []  # header, indexes, statistics...: nothing a reader of the data needs


def _proves_itself(data: bytes, pos: int) -> bool:
    """A record at ``pos`` that random bytes would hardly imitate (the resync targets)."""
    framing = _body(data, pos)
    if framing is None:
        return False
    opcode, length = framing
    try:
        if opcode == Opcode.CHUNK:
            _chunk(data, pos, length)
            return True
        if opcode == Opcode.ATTACHMENT:
            return _attachment_ok(data, pos, length) and bool(_read(opcode, data, pos, length))
    except Exception:  # noqa: BLE001 - any failure: not a record start
        return False
    return opcode == Opcode.DATA_END and length == 4


def _resync(data: bytes, pos: int) -> int | None:
    """The next position after ``pos`` where a record proves itself, or None."""
    targets = (bytes([Opcode.CHUNK]), bytes([Opcode.ATTACHMENT]), bytes([Opcode.DATA_END]))
    q = pos + 1
    while q < len(data):
        nxt = [i for i in (data.find(t, q) for t in targets) if i >= 0]
        if not nxt:
            return None
        q = min(nxt)
        if _proves_itself(data, q):
            return q
        q += 1
    return None


def _chunk_damage(data: bytes, pos: int, length: int, reason: str) -> Damage:
    damage = Damage(pos, 9 + length, "chunk", reason=reason)
    try:  # the header's time range, if its fields still parse
        stream = _stream(data, pos + 9, length)
        damage.start_ns, damage.end_ns = stream.read8(), stream.read8()
    except Exception:  # noqa: BLE001 - a header cut short: the range stays unknown
        pass
    return damage


def _count_indexes(data: bytes, pos: int, damage: Damage) -> int:
    """Count the messages of ``damage`` from the message index records at ``pos`` (which
    follow their chunk); returns the position after them."""
    total = 0
    times: list[int] = []
    seen = False
    while True:
        framing = _body(data, pos)
        if framing is None or framing[0] != Opcode.MESSAGE_INDEX:
            break
        try:
            index = MessageIndex.read(_stream(data, pos + 9, framing[1]))
        except Exception:  # noqa: BLE001 - a damaged index: count unknown
            return pos
        seen = True
        total += len(index.records)
        times.extend(t for t, _ in index.records)
        pos += 9 + framing[1]
    if seen:
        damage.messages = total
        if times and (damage.start_ns is None or damage.start_ns > min(times)):
            damage.start_ns, damage.end_ns = min(times), max(times)
    return pos


def walk(data: bytes, start: int = 8) -> Walk:
    """Every readable record of the data section of the MCAP bytes ``data`` (from ``start``,
    after the magic); see the module docstring."""
    out = Walk([], [])
    pos = start
    while pos < len(data):
        framing = _body(data, pos)
        if framing is None:
            nxt = None if pos + 9 > len(data) else _resync(data, pos)
            if nxt is None:
                if pos + 9 > len(data) or data[pos] in _KNOWN:
                    out.cut = "file ends inside a record"  # a cut, not damage
                else:
                    out.damage.append(Damage(pos, len(data) - pos, "bytes", reason="bad framing"))
                    out.cut = "damaged to the end"
                break
            out.damage.append(Damage(pos, nxt - pos, "bytes", reason="bad framing"))
            pos = nxt
            continue
        opcode, length = framing
        if opcode in (Opcode.DATA_END, Opcode.FOOTER):
            out.finished = True
            break
        try:
            out.records.extend(_read(opcode, data, pos, length))
        except Exception as exc:  # noqa: BLE001 - damaged content: skip the record
            reason = " ".join(str(exc).split(",")[0].split())[:80] or type(exc).__name__
            pos_after = pos + 9 + length
            if opcode == Opcode.CHUNK:
                damage = _chunk_damage(data, pos, length, reason)
                out.damage.append(damage)
                pos = _count_indexes(data, pos_after, damage)
                continue
            out.damage.append(
                Damage(pos, 9 + length, Opcode(opcode).name.lower(), 0, reason=reason)
            )
            pos = pos_after
            continue
        pos += 9 + length
    if out.cut is None and not out.finished:
        out.cut = "file ends without footer"
    return out


def iter_messages(records: list[McapRecord]) -> Iterator[tuple[Channel, Schema | None, Message]]:
    """The messages of ``records`` with their channel and schema (in file order)."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    for rec in records:
        if type(rec) is Message:
            channel = channels.get(rec.channel_id)
            if channel is not None:
                yield channel, schemas.get(channel.schema_id), rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Schema):
            schemas[rec.id] = rec
