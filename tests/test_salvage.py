"""Logs are salvaged, not rejected (issue 13): a damaged chunk in the middle of a run log, or the
first one, is skipped with a warning naming what was lost, and every command that reads logs
(report, rerun, export, replay) works on the rest (bus_sim/mcaplog/salvage.py, reader.py)."""

from __future__ import annotations

import logging
import re

import can
import pytest
from mcap.reader import SeekingReader

from bus_sim.cli import main
from bus_sim.logs.log_trace import load_run
from bus_sim.mcaplog.reader import McapFile
from bus_sim.mcaplog.salvage import walk
from bus_sim.runners import run_in_loop
from hil_scenarios import shipped
from hil_scenarios.loader import loads_scenario


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """A 1 h Case 1 log (4 chunks of about 90 ticks) and its chunk indexes."""
    text = re.sub(r"duration_h = [0-9.]+", "duration_h = 1.0", shipped("case1").read_text())
    sc = loads_scenario(text, source=str(shipped("case1")), name="case1_salvage")
    path = tmp_path_factory.mktemp("salvage") / "clean.mcap"
    run_in_loop(sc, str(path), reply_timeout_s=2.0)
    with open(path, "rb") as f:
        chunks = sorted(
            SeekingReader(f).get_summary().chunk_indexes, key=lambda ci: ci.chunk_start_offset
        )
    assert len(chunks) >= 3
    return path, chunks


def _messages(path) -> tuple[int, McapFile]:
    mf = McapFile(str(path))
    n = sum(1 for _ in mf.messages(lambda c, s: True))
    mf.close()
    return n, mf


def _damaged(tmp_path, clean, which: int, name="damaged.mcap", cut: int | None = None):
    path, chunks = clean
    data = bytearray(path.read_bytes())
    ci = chunks[which]
    data[ci.chunk_start_offset + ci.chunk_length // 2] ^= 0x5A  # inside its compressed data
    if cut is not None:
        data = data[:cut]
    out = tmp_path / name
    out.write_bytes(bytes(data))
    return out, ci


@pytest.mark.parametrize("which", [0, 1], ids=["first", "middle"])
def test_a_damaged_chunk_is_skipped_and_counted(tmp_path, clean, caplog, which):
    """One flipped byte in a chunk: its messages are lost (counted from the message indexes),
    every other chunk is read, and a warning names the chunk's offset, messages and time."""
    total, _ = _messages(clean[0])
    path, ci = _damaged(tmp_path, clean, which)
    with caplog.at_level(logging.WARNING, logger="bus_sim.mcaplog"):
        n, mf = _messages(path)
    [damage] = mf.damaged
    assert damage.offset == ci.chunk_start_offset and damage.what == "chunk"
    assert damage.messages is not None and 1000 < damage.messages < total / 2
    assert n == total - damage.messages
    assert (damage.start_ns, damage.end_ns) == (ci.message_start_time, ci.message_end_time)
    assert not mf.truncated
    warning = " ".join(r.getMessage() for r in caplog.records)
    assert f"chunk at byte {ci.chunk_start_offset:,}" in warning
    assert f"{damage.messages:,} messages" in warning and "the rest of the file is read" in warning


def test_load_run_returns_the_ticks_of_the_other_chunks(tmp_path, clean):
    """The trace of a log with a damaged middle chunk is the clean trace without that chunk's
    ticks (the Sync sequence restarts after the gap)."""
    full = load_run(str(clean[0])).trace
    path, ci = _damaged(tmp_path, clean, 1)
    run = load_run(str(path))
    assert len(run.damaged) == 1 and not run.truncated
    t0, t1 = ci.message_start_time / 1e9 / 3600, ci.message_end_time / 1e9 / 3600
    kept = [(i, t) for i, t in enumerate(full.t) if not t0 - 1e-9 <= t <= t1 + 1e-9]
    # the ticks on both sides of the gap; at most one tick at each edge is cut in two
    assert len(full.t) - len(kept) - 2 <= full.t.size - run.trace.t.size <= len(full.t) - len(kept)
    for j, t in enumerate(run.trace.t):
        i = int(round(t / run.scenario.timing.period_h))
        if run.trace.alive[j].all() and full.alive[i].all():
            assert (run.trace.ehat[j] == full.ehat[i]).all()


def test_stream_reading_skips_a_damaged_chunk_and_resyncs_after_bad_framing(tmp_path, clean):
    """Without a summary (cut file) the reader walks the records: a chunk failing its CRC is
    skipped with its message count (from the message indexes after it); a broken record
    length makes it scan for the next chunk that proves itself."""
    path, chunks = clean
    end = chunks[-1].chunk_start_offset  # the last chunk and the summary cut off
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:end])
    m_cut, mf0 = _messages(cut)
    assert mf0.truncated and not mf0.damaged
    damaged, ci = _damaged(tmp_path, clean, 1, cut=end)
    n, mf = _messages(damaged)
    assert mf.truncated and [d.offset for d in mf.damaged] == [ci.chunk_start_offset]
    assert mf.damaged[0].messages == _lost(clean, 1)  # as counted through the chunk index
    assert n == m_cut - mf.damaged[0].messages
    # framing: flip the high byte of the middle chunk's record length
    data = bytearray(path.read_bytes()[:end])
    data[chunks[1].chunk_start_offset + 8] ^= 0x40
    result = walk(bytes(data))
    assert [d.what for d in result.damage] == ["bytes"]
    gap = result.damage[0]
    assert gap.offset == chunks[1].chunk_start_offset
    assert gap.offset + gap.length >= chunks[2].chunk_start_offset  # resynced at a chunk
    assert gap.offset + gap.length <= chunks[2].chunk_start_offset + 1


def _lost(clean, which: int) -> int:
    path, chunks = clean
    mf = McapFile(str(path))
    ci = chunks[which]
    return mf._index_damage(ci, ValueError("x")).messages


def test_every_command_reads_the_rest_with_a_warning(tmp_path, clean, capsys, caplog):
    path, _ = _damaged(tmp_path, clean, 1)
    caplog.set_level(logging.WARNING, logger="bus_sim.mcaplog")
    # export: every frame of the other chunks (one chunk of four holds about a quarter)
    out = tmp_path / "frames.csv"
    assert main(["export", str(clean[0]), str(out)]) == 0
    frames = len(out.read_text().splitlines()) - 1
    assert main(["export", str(path), str(out)]) == 0
    assert "damaged chunk at byte" in caplog.text
    exported = len(out.read_text().splitlines()) - 1
    assert 0.6 * frames < exported < 0.9 * frames
    # rerun: compared up to the damaged part
    assert main(["rerun", str(path), "-q"]) == 0
    err = capsys.readouterr().err
    assert "damaged chunk at byte" in err and "compared up to" in err
    # replay onto a virtual bus: the frames of the intact chunks go out
    received = 0
    with can.Bus(interface="virtual", channel="salvage_replay") as rx:
        code = main(["replay", str(path), "-i", "virtual", "-c", "salvage_replay", "--max", "-q"])
        assert code == 0
        while rx.recv(0) is not None:
            received += 1
    assert received == exported
    # report: figures from the rest
    assert main(["report", str(path), "-o", str(tmp_path / "rep"), "--format", "png"]) == 0
    assert any((tmp_path / "rep").iterdir())
