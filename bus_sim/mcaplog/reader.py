"""Reading MCAP files with the ``mcap`` package: indexed when finished, salvaged when cut.

A finished file (footer and summary present) is read through its summary with
:class:`mcap.reader.SeekingReader`: the chunk indexes say where each chunk is, chunks without a
wanted channel (by their message indexes) are skipped, each chunk is read, decompressed and
CRC-checked by the library. A file without a readable summary (a killed writer, a copy cut
short) or a stream that cannot seek is read front to back by :func:`bus_sim.mcaplog.salvage.walk`
up to the last whole chunk (``truncated`` is set and ``problem`` says why).

Damage is salvaged, not rejected: a chunk that fails its CRC or does not decompress (or,
reading front to back, bytes whose record framing is broken) is skipped with a warning on the
``bus_sim.mcap_can`` logger naming what was lost (byte offset, messages and log-time range,
:class:`bus_sim.mcaplog.salvage.Damage`, collected in :attr:`McapFile.damaged`) and the rest
of the file is read.

Messages come in log-time order (file order among equal times): chunks are taken by start
time and their messages merged by log time; a chunk whose messages are in order and end
before the next chunk starts is handed out as it is (the common case of a logger's file).
"""

from __future__ import annotations

import heapq
import io
import itertools
import logging
import os
from collections.abc import Callable, Iterator
from typing import IO

from mcap.data_stream import ReadDataStream
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.summary import Summary

from bus_sim.mcaplog.salvage import Damage, walk
from dbc.errors import LogFileError

LOG = logging.getLogger(__name__)
_WARNED: set[tuple[str, int]] = set()  # (file, offset) already warned about in this process

MAGIC = b"\x89MCAP0\r\n"

#: What a reader keeps of a message: (channel, schema or None, message record).
Item = tuple[Channel, Schema | None, Message]

#: Which channels a reader wants: ``want(channel, schema)``.
Want = Callable[[Channel, Schema | None], bool]

#: What a damaged or cut file raises in the library: a record cut short, a bad CRC, a chunk that
#: does not decompress (zstandard's errors are plain ``Exception``), lengths out of range.
_READ_ERRORS: tuple[type[BaseException], ...] = (Exception,)


class McapFile:
    """An MCAP file opened for reading (see the module docstring).

    :param file: path or binary file object (a file object is not closed by :meth:`close`).
    :raises LogFileError: no such file, unreadable, or not MCAP (one line, naming the file).
    """

    def __init__(self, file: str | os.PathLike[str] | IO[bytes]) -> None:
        if isinstance(file, (str, os.PathLike)):
            self.name = os.fspath(file)
            try:
                self.stream: IO[bytes] = open(self.name, "rb")  # noqa: SIM115 - closed in close()
            except FileNotFoundError:
                raise LogFileError(f"{self.name}: no such file") from None
            except OSError as exc:
                raise LogFileError(f"{self.name}: cannot read: {exc.strerror or exc}") from None
            self._own = True
        else:
            self.name = getattr(file, "name", "<stream>")
            self.stream = file
            self._own = False
        self.truncated = False
        self.problem: str | None = None
        self.damaged: list[Damage] = []  # what was skipped (damaged chunks, resync gaps)
        self._metadata: dict[str, dict[str, str]] | None = None
        self._attachments: dict[str, Attachment] | None = None
        self._salvaged: list[tuple[int, int, Channel, Schema | None, Message]] | None = None
        try:
            magic = self.stream.read(8)
        except OSError as exc:
            self.close()
            raise LogFileError(f"{self.name}: cannot read: {exc}") from None
        if magic != MAGIC:
            self.close()
            what = "empty file" if not magic else "bad magic bytes"
            raise LogFileError(f"{self.name}: not an MCAP file ({what})")
        self._reader: SeekingReader | None = None
        self._summary: Summary | None = None
        if self.stream.seekable():  # else: read as a stream (truncated if it ends early)
            self._open_indexed()

    def close(self) -> None:
        if self._own:
            self.stream.close()

    def _mark_truncated(self, why: str) -> None:
        if not self.truncated:
            self.truncated = True
            self.problem = why

    # -- finished files: the summary -------------------------------------------------------------

    def _open_indexed(self) -> None:
        f = self.stream
        f.seek(-8, io.SEEK_END)
        if f.read(8) != MAGIC or f.tell() < 8 + 29 + 8:
            self._mark_truncated("no footer")
            return
        try:
            f.seek(0)
            reader = SeekingReader(f, validate_crcs=True)
            summary = reader.get_summary()
        except _READ_ERRORS as exc:
            self._mark_truncated(f"no readable summary ({type(exc).__name__})")
            return
        stats = summary.statistics if summary is not None else None
        if summary is None or stats is None or (stats.message_count and not summary.chunk_indexes):
            return  # finished, but without the indexes to seek by: read front to back
        self._reader, self._summary = reader, summary
        try:  # both are small and wanted after the messages were read (and the file closed)
            self._metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            self._attachments = {a.name: a for a in reader.iter_attachments()}
        except _READ_ERRORS as exc:
            self._mark_truncated(f"damaged metadata or attachment ({exc})")
            self._reader = self._summary = None
            self._metadata = self._attachments = None

    @property
    def summary(self) -> Summary | None:
        """The summary of a finished file (channels, schemas, statistics); None for a cut one."""
        return self._summary

    # -- metadata and attachments --------------------------------------------------------------

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata records by name (of a cut file: those before the cut)."""
        if self._metadata is None:
            self._salvage()
        return self._metadata or {}

    @property
    def attachments(self) -> dict[str, Attachment]:
        """Attachment records by name (of a cut file: those before the cut)."""
        if self._attachments is None:
            self._salvage()
        return self._attachments or {}

    # -- messages ------------------------------------------------------------------------------

    def messages(self, want: Want) -> Iterator[Item]:
        """The messages of the wanted channels, in log-time order."""
        if self._reader is None:
            return self._salvaged_messages(want)
        return itertools.chain.from_iterable(self._indexed_batches(want))

    def _indexed_batches(self, want: Want) -> Iterator[list[Item]]:
        summary = self._summary
        assert summary is not None
        wanted: dict[int, tuple[Channel, Schema | None]] = {}
        for cid, channel in summary.channels.items():
            schema = summary.schemas.get(channel.schema_id) if channel.schema_id else None
            if want(channel, schema):
                wanted[cid] = (channel, schema)
        if not wanted:
            return
        chunks = [
            ci
            for ci in summary.chunk_indexes
            if not ci.message_index_offsets
            or not wanted.keys().isdisjoint(ci.message_index_offsets)
        ]
        chunks.sort(key=lambda ci: (ci.message_start_time, ci.chunk_start_offset))
        heap: list[tuple[int, int, Item]] = []
        seq = 0
        f = self.stream
        for k, ci in enumerate(chunks):
            bound = chunks[k + 1].message_start_time if k + 1 < len(chunks) else None
            try:
                f.seek(ci.chunk_start_offset + 9)
                records = breakup_chunk(Chunk.read(ReadDataStream(f)), validate_crc=True)
            except _READ_ERRORS as exc:
                self._damaged(self._index_damage(ci, exc))
                continue
            items = []
            last = -1
            in_order = True
            for record in records:
                if type(record) is Message:
                    entry = wanted.get(record.channel_id)
                    if entry is not None:
                        if record.log_time < last:
                            in_order = False
                        last = record.log_time
                        items.append((entry[0], entry[1], record))
            if not heap and in_order and (bound is None or last <= bound):
                yield items
                continue
            for item in items:
                heapq.heappush(heap, (item[2].log_time, seq, item))
                seq += 1
            ready = []
            while heap and (bound is None or heap[0][0] <= bound):
                ready.append(heapq.heappop(heap)[2])
            yield ready
        yield [entry[2] for entry in sorted(heap)]

    # -- cut files: one pass front to back --------------------------------------------------------

    def _salvage(self) -> None:
        """Read every intact record up to the data end (once); damage is skipped."""
        if self._salvaged is not None:
            return
        self._salvaged = []
        self._metadata = {}
        self._attachments = {}
        try:
            if self.stream.seekable():
                self.stream.seek(0)
                data = self.stream.read()
            else:  # the magic was read already
                data = MAGIC + self.stream.read()
        except OSError as exc:
            self._mark_truncated(f"cannot read: {exc}")
            return
        result = walk(data)
        for damage in result.damage:
            self._damaged(damage)
        if not result.finished:
            self._mark_truncated(result.cut or "file ends without footer")
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        seq = 0
        for rec in result.records:
            if type(rec) is Message:
                channel = channels.get(rec.channel_id)
                if channel is not None:
                    schema = schemas.get(channel.schema_id)
                    self._salvaged.append((rec.log_time, seq, channel, schema, rec))
                    seq += 1
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Metadata):
                self._metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Attachment):
                self._attachments[rec.name] = rec
        self._salvaged.sort(key=lambda e: (e[0], e[1]))

    # -- damage ----------------------------------------------------------------------------------

    def _damaged(self, damage: Damage) -> None:
        """Note a skipped part (once per offset) and warn about it (once per process)."""
        if any(d.offset == damage.offset for d in self.damaged):
            return
        self.damaged.append(damage)
        key = (self.name, damage.offset)
        if key not in _WARNED:
            _WARNED.add(key)
            LOG.warning(
                "%s: damaged %s; the rest of the file is read", self.name, damage.describe()
            )

    def _index_damage(self, ci, exc: BaseException) -> Damage:
        """What the damaged chunk of chunk index ``ci`` held (its message indexes count it)."""
        reason = " ".join(str(exc).split(",")[0].split())[:80] or type(exc).__name__
        damage = Damage(
            ci.chunk_start_offset,
            ci.chunk_length,
            "chunk",
            start_ns=ci.message_start_time,
            end_ns=ci.message_end_time,
            reason=reason,
        )
        try:
            total = 0
            for offset in ci.message_index_offsets.values():
                self.stream.seek(offset + 9)
                total += len(MessageIndex.read(ReadDataStream(self.stream)).records)
            damage.messages = total
        except _READ_ERRORS:
            pass  # the indexes are damaged too: the count stays unknown
        return damage

    def _salvaged_messages(self, want: Want) -> Iterator[Item]:
        self._salvage()
        assert self._salvaged is not None
        verdict: dict[int, bool] = {}
        for _, _, channel, schema, message in self._salvaged:
            ok = verdict.get(channel.id)
            if ok is None:
                ok = verdict[channel.id] = want(channel, schema)
            if ok:
                yield channel, schema, message
