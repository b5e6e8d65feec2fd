"""bus_sim/mcaplog/fastpath.py: the fast message path writes the file the ``mcap`` library
writes, byte for byte, and it is the path McapLog takes with the pinned library; a writer
whose private state is not the expected one gets the library's own ``add_message``."""

from __future__ import annotations

import io
import random

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer

from bus_sim.mcaplog import fastpath
from bus_sim.mcaplog.writer import McapLog


def _write(fast: bool, messages, chunks: int) -> bytes:
    """``messages`` (channel, log time, payload) into an MCAP file, chunks closed by hand
    (as McapLog closes them) ``chunks`` times, by the fast path or the library."""
    out = io.BytesIO()
    writer = Writer(out, chunk_size=1 << 62, compression=CompressionType.ZSTD,
                    index_types=IndexType.ALL, enable_crcs=True)  # fmt: skip
    writer.start(profile="test", library="test")
    schema = writer.register_schema("s", "jsonschema", b"{}")
    for topic in ("/a", "/b", "/c"):
        writer.register_channel(topic, "json", schema)
    append = fastpath.message_appender(writer)
    assert fastpath.is_fast(append)
    every = max(1, len(messages) // chunks)
    for i, (channel, t, payload) in enumerate(messages):
        if fast:
            append(channel, t, payload, t + 7)
        else:
            writer.add_message(channel, t, payload, t + 7)
        if (i + 1) % every == 0:
            writer.flush()  # closes the chunk: its record, message indexes, chunk index
    writer.finish()
    return out.getvalue()


def _messages(n: int, seed: int) -> list[tuple[int, int, bytes]]:
    """Channels 1..3, times that mostly rise but also step back (out of order within a chunk),
    payloads of 0..40 bytes."""
    rng = random.Random(seed)
    t = 1_000_000
    out = []
    for _ in range(n):
        t += rng.randint(-2_000, 10_000)
        payload = bytes(rng.randrange(256) for _ in range(rng.randint(0, 40)))
        out.append((rng.randint(1, 3), max(t, 0), payload))
    return out


@pytest.mark.parametrize("seed,chunks", [(1, 1), (2, 7), (3, 40)])
def test_the_fast_path_writes_the_librarys_bytes(seed, chunks):
    messages = _messages(3000, seed)
    fast, library = _write(True, messages, chunks), _write(False, messages, chunks)
    assert fast == library
    # and the file reads back: every message, its channel, times and payload
    summary = make_reader(io.BytesIO(fast)).get_summary()
    assert summary is not None and summary.statistics.message_count == len(messages)
    read = [(m.channel_id, m.log_time, m.data, m.publish_time)
            for _, _, m in make_reader(io.BytesIO(fast)).iter_messages(log_time_order=False)]  # fmt: skip
    assert read == [(c, t, p, t + 7) for c, t, p in messages]


def test_mcaplog_takes_the_fast_path():
    log = McapLog(io.BytesIO())
    try:
        assert fastpath.is_fast(log._append)
    finally:
        log.close()


def test_an_unknown_writer_state_falls_back_to_the_library():
    out = io.BytesIO()
    writer = Writer(out, chunk_size=1 << 62)
    writer.start(profile="test", library="test")
    del writer._Writer__chunk_builder  # as if another mcap release kept it elsewhere
    append = fastpath.message_appender(writer)
    assert not fastpath.is_fast(append)
