"""The MCAP plugin: round trips, python-can's own tools, truncated and foreign files, McapLog."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import pytest
from childproc import default_sigint
from waiting import process_sleeping, wait_until

from bus_sim.mcaplog import (
    CAN_FRAME_SCHEMA,
    CAN_FRAME_SCHEMA_NAME,
    McapLog,
    McapReader,
    McapWriter,
    iter_json,
)
from dbc.errors import LogFileError

mcap_reader = pytest.importorskip("mcap.reader")

T0 = 1_700_000_000.0


def sample_frames() -> list[can.Message]:
    """Classic, extended, FD (with BRS/ESI), remote, error and sent frames on three channels."""
    return [
        can.Message(timestamp=T0 + 0.000123, arbitration_id=0x181, is_extended_id=False,
                    data=bytes([1, 2, 3, 4, 5, 6, 7, 8]), channel="can0"),
        can.Message(timestamp=T0 + 0.0105, arbitration_id=0x1ABCDEF, is_extended_id=True,
                    data=b"\x00\xff", channel="can0"),
        can.Message(timestamp=T0 + 0.02, arbitration_id=0x123, is_extended_id=False, is_fd=True,
                    bitrate_switch=True, error_state_indicator=True, data=bytes(range(64)),
                    channel="can1"),
        can.Message(timestamp=T0 + 0.03, arbitration_id=0x18FF50E5, is_extended_id=True,
                    is_fd=True, data=bytes(range(12)), channel="can1"),
        can.Message(timestamp=T0 + 0.04, arbitration_id=0x7FF, is_extended_id=False,
                    is_remote_frame=True, dlc=4, channel="can0"),
        can.Message(timestamp=T0 + 0.05, arbitration_id=0x1F000000, is_extended_id=True,
                    is_remote_frame=True, dlc=0, channel="can0"),
        can.Message(timestamp=T0 + 0.06, arbitration_id=0x00000080, is_extended_id=True,
                    is_error_frame=True, dlc=8, data=bytes(8), channel="can0"),
        can.Message(timestamp=T0 + 0.07, arbitration_id=0x281, is_extended_id=False,
                    data=b"\x10\x20\x30", is_rx=False, channel="can0"),
        can.Message(timestamp=T0 + 0.08, arbitration_id=0x080, is_extended_id=False, data=b"",
                    channel="can0"),
    ]  # fmt: skip


FIELDS = (
    "arbitration_id",
    "is_extended_id",
    "is_remote_frame",
    "is_error_frame",
    "is_fd",
    "bitrate_switch",
    "error_state_indicator",
    "dlc",
    "data",
    "is_rx",
)


def write_mcap(path: Path, frames, **kwargs) -> None:
    with McapWriter(path, **kwargs) as writer:
        for msg in frames:
            writer.on_message_received(msg)


def test_round_trip_is_exact_and_agrees_with_blf(tmp_path):
    frames = sample_frames()
    write_mcap(tmp_path / "x.mcap", frames)
    with McapReader(tmp_path / "x.mcap") as reader:
        ours = list(reader)
        assert reader.truncated is False
    with can.BLFWriter(tmp_path / "x.blf") as blf_writer:
        for msg in frames:
            blf_writer.on_message_received(msg)
    theirs = list(can.BLFReader(tmp_path / "x.blf"))
    assert len(ours) == len(theirs) == len(frames)
    for original, mine, blf in zip(frames, ours, theirs, strict=True):
        # ours: every field, the float timestamp bit for bit, the channel name
        assert mine.timestamp == original.timestamp
        assert mine.channel == original.channel
        for field in FIELDS:
            assert getattr(mine, field) == getattr(original, field), field
        assert mine.equals(original, timestamp_delta=None)
        # python-can's BLF: the same values wherever BLF keeps them
        for field in FIELDS:
            if field == "is_rx" and original.is_error_frame:
                continue  # BLF's error frame object has no direction flag
            if field == "data" and original.is_remote_frame:
                continue
            assert getattr(mine, field) == getattr(blf, field), field
        assert mine.timestamp == pytest.approx(blf.timestamp, abs=1e-6)


def test_channel_none_and_int_survive(tmp_path):
    frames = [
        can.Message(timestamp=1.5, arbitration_id=1, data=b"a", channel=None),
        can.Message(timestamp=2.5, arbitration_id=2, data=b"b", channel=3),
    ]
    write_mcap(tmp_path / "c.mcap", frames)
    back = list(McapReader(tmp_path / "c.mcap"))
    assert [m.channel for m in back] == [None, 3]
    with open(tmp_path / "c.mcap", "rb") as f:
        topics = {ch.topic for _, ch, _ in mcap_reader.make_reader(f).iter_messages()}
    assert topics == {"/can/can0", "/can/3"}


def test_logger_and_logreader_pick_the_plugin_by_suffix(tmp_path):
    path = tmp_path / "by_suffix.mcap"
    logger = can.Logger(path)
    assert isinstance(logger, McapWriter)
    for msg in sample_frames():
        logger(msg)
    logger.stop()
    reader = can.LogReader(path)
    assert isinstance(reader, McapReader)
    assert len(list(reader)) == len(sample_frames())


def test_file_is_standard_mcap_with_the_documented_schema(tmp_path):
    frames = sample_frames()
    path = tmp_path / "std.mcap"
    write_mcap(path, frames)
    with open(path, "rb") as f:
        reader = mcap_reader.make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(frames)
        assert {s.name for s in summary.schemas.values()} == {CAN_FRAME_SCHEMA_NAME}
        assert all(s.encoding == "jsonschema" for s in summary.schemas.values())
        assert json.loads(next(iter(summary.schemas.values())).data) == CAN_FRAME_SCHEMA
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        # every chunk has a message index per channel in it (Foxglove's indexed reader needs them)
        assert all(ci.message_index_offsets for ci in summary.chunk_indexes)
        indexed = {c for ci in summary.chunk_indexes for c in ci.message_index_offsets}
        assert indexed == set(summary.channels)
        assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
        seen = list(reader.iter_messages(log_time_order=True))
    assert len(seen) == len(frames)
    for (_, channel, message), original in zip(seen, frames, strict=True):
        assert channel.topic == f"/can/{original.channel}"
        assert message.log_time == message.publish_time
        assert message.log_time == pytest.approx(original.timestamp * 1e9, abs=256)
        body = json.loads(message.data)
        assert set(body) == set(CAN_FRAME_SCHEMA["required"])
        assert body["timestamp"] == original.timestamp
        assert body["arbitration_id"] == original.arbitration_id


def run_python(args, **kwargs):
    return subprocess.run(
        [sys.executable, *args], capture_output=True, text=True, timeout=60, **kwargs
    )


def test_can_player_replays_our_mcap_onto_a_virtual_bus(tmp_path):
    frames = [m for m in sample_frames() if not m.is_error_frame]
    write_mcap(tmp_path / "play.mcap", frames)
    # -v raises python-can's player verbosity to 3: it prints every frame it sends
    done = run_python(["-m", "can.player", "-i", "virtual", "-v", str(tmp_path / "play.mcap")])
    assert done.returncode == 0, done.stderr
    printed = [line for line in done.stdout.splitlines() if line.startswith("Timestamp:")]
    assert len(printed) == len(frames)
    assert [int(line.split("ID:")[1].split()[0], 16) for line in printed] == [
        m.arbitration_id for m in frames
    ]


def test_can_logconvert_mcap_to_blf(tmp_path):
    frames = sample_frames()
    write_mcap(tmp_path / "in.mcap", frames)
    done = run_python(["-m", "can.logconvert", str(tmp_path / "in.mcap"), str(tmp_path / "o.blf")])
    assert done.returncode == 0, done.stderr
    back = list(can.BLFReader(tmp_path / "o.blf"))
    assert [(m.arbitration_id, m.is_fd, bytes(m.data)) for m in back] == [
        (m.arbitration_id, m.is_fd, bytes(m.data)) for m in frames
    ]


def test_can_logger_writes_a_finished_mcap_on_ctrl_c(tmp_path):
    path = tmp_path / "logger.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "can.logger", "-i", "virtual", "-f", str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=default_sigint,
    )
    try:
        assert "Can Logger" in _read_until(proc, "Can Logger")
        # the logger opens the file after printing its banner, then waits in bus.recv(1):
        # Ctrl-C once it waits there, not while it is still setting up
        wait_until(lambda: path.exists() and path.stat().st_size > 0, "the logger's file")
        wait_until(lambda: process_sleeping(proc.pid), "the logger waiting in bus.recv")
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
    with McapReader(path) as reader:
        assert list(reader) == []
        assert reader.truncated is False  # summary and footer written on Ctrl-C


def _read_until(proc, marker: str, timeout: float = 30.0) -> str:
    text = ""
    deadline = time.monotonic() + timeout
    while marker not in text and time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        text += line
    return text


def numbered_frames(n: int, t0: float = 100.0, dt: float = 0.001) -> list[can.Message]:
    return [
        can.Message(timestamp=t0 + i * dt, arbitration_id=0x200 + i % 8, is_extended_id=False,
                    data=i.to_bytes(8, "little"), channel="can0")
        for i in range(n)
    ]  # fmt: skip


def test_file_cut_short_reads_up_to_the_last_whole_chunk(tmp_path):
    frames = numbered_frames(3000)
    path = tmp_path / "full.mcap"
    write_mcap(path, frames, chunk_size=16 * 1024)
    with open(path, "rb") as f:
        chunks = mcap_reader.make_reader(f).get_summary().chunk_indexes
    assert len(chunks) > 5
    k = len(chunks) // 2
    cut = chunks[k].chunk_start_offset + chunks[k].chunk_length // 2
    data = path.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[:cut])
    reader = McapReader(tmp_path / "cut.mcap")
    back = list(reader)
    expected = [m for m in frames if m.timestamp * 1e9 <= chunks[k - 1].message_end_time + 1]
    assert reader.truncated is True
    assert reader.problem
    assert len(back) == len(expected) > 0
    assert all(a.equals(b, timestamp_delta=None) for a, b in zip(back, expected, strict=True))
    # the summary and footer alone missing: everything is still there
    (tmp_path / "nofooter.mcap").write_bytes(
        data[: chunks[-1].chunk_start_offset + 10_000_000][:-40]
    )
    reader = McapReader(tmp_path / "nofooter.mcap")
    assert len(list(reader)) == len(frames)
    assert reader.truncated is True


def test_file_of_a_killed_writer_is_readable(tmp_path):
    path = tmp_path / "killed.mcap"
    script = textwrap.dedent(
        f"""
        import can, sys
        from bus_sim.mcaplog import McapLog
        log = McapLog({str(path)!r}, chunk_size=16 * 1024)
        i = 0
        while True:
            log.write_frame(can.Message(timestamp=100 + i * 0.001, arbitration_id=0x181,
                            is_extended_id=False, data=i.to_bytes(8, "little"),
                            channel="can0"))
            i += 1
            if i == 5000:
                print("written", flush=True)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "written"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    reader = McapReader(path)
    back = list(reader)
    assert reader.truncated is True
    assert len(back) >= 5000 - 100  # at most one 16 kB chunk (~60 frames) lost
    assert [int.from_bytes(m.data, "little") for m in back] == list(range(len(back)))
    assert all(m.channel == "can0" for m in back)


@pytest.mark.parametrize(
    "content", [b"", b"not an mcap file at all\n", b"\x89MCAP1\r\n" + bytes(40)]
)
def test_non_mcap_file_is_a_one_line_log_file_error(tmp_path, content):
    path = tmp_path / "bogus.mcap"
    path.write_bytes(content)
    for opener in (McapReader, can.LogReader, lambda p: list(iter_json(p))):
        with pytest.raises(LogFileError) as info:
            opener(path)
        text = str(info.value)
        assert "\n" not in text
        assert str(path) in text
        assert "not an MCAP file" in text


def test_missing_file_is_a_log_file_error(tmp_path):
    with pytest.raises(LogFileError, match="no such file"):
        McapReader(tmp_path / "missing.mcap")


def test_frames_come_out_in_log_time_order_across_chunks(tmp_path):
    frames = numbered_frames(2000)
    # two buses with clocks 0.25 s apart, interleaved in the file
    shuffled = []
    for i in range(0, 1000):
        shuffled.append(frames[1000 + i])
        shuffled.append(frames[i])
    write_mcap(tmp_path / "ooo.mcap", shuffled, chunk_size=8 * 1024)
    back = list(McapReader(tmp_path / "ooo.mcap"))
    assert [m.timestamp for m in back] == sorted(m.timestamp for m in frames)
    assert [bytes(m.data) for m in back] == [bytes(m.data) for m in frames]


def test_other_json_layouts_of_the_frame_fields_are_read(tmp_path):
    frames = sample_frames()
    path = tmp_path / "foreign.mcap"
    with McapLog(path) as log:
        channel_ids = {}
        for msg in frames:
            topic = f"/can/{msg.channel}"
            if topic not in channel_ids:
                channel_ids[topic] = log.add_channel(topic, CAN_FRAME_SCHEMA_NAME, CAN_FRAME_SCHEMA)
            body = {  # another writer: other order, spaces, data before id
                "data": __import__("base64").b64encode(bytes(msg.data)).decode(),
                "timestamp": msg.timestamp,
                "dlc": msg.dlc,
                "is_fd": msg.is_fd,
                "arbitration_id": msg.arbitration_id,
                "is_extended_id": msg.is_extended_id,
                "is_remote_frame": msg.is_remote_frame,
                "is_error_frame": msg.is_error_frame,
                "bitrate_switch": msg.bitrate_switch,
                "error_state_indicator": msg.error_state_indicator,
                "is_rx": msg.is_rx,
                "channel": msg.channel,
            }
            payload = json.dumps(body).encode()
            log.write_json(topic, payload, int(round(msg.timestamp * 1e9)))
    back = list(McapReader(path))
    assert len(back) == len(frames)
    for a, b in zip(back, frames, strict=True):
        assert a.equals(b, timestamp_delta=None)
        assert a.timestamp == b.timestamp


def test_mcap_log_channels_json_metadata_and_iter_json(tmp_path):
    path = tmp_path / "run.mcap"
    schema = {"type": "object", "properties": {"t": {"type": "number"}}}
    with McapLog(path) as log:
        truth = log.add_channel("/sim/truth", "bess_hil.Truth", schema)
        assert log.add_channel("/sim/truth", "bess_hil.Truth", schema) == truth
        log.add_metadata("run", {"scenario": "case1.toml", "seed": "7"})
        for k in range(5):
            log.write_json("/sim/truth", {"t": k * 0.5, "soc": [0.8, math.nan]}, k * 500_000_000)
        log.write_json(truth, b'{"t":9.0,"soc":[0.1,0.2]}', 9_000_000_000)
        for msg in numbered_frames(3, t0=1.0):
            log.write_frame(msg)
        with pytest.raises(ValueError, match="add_channel"):
            log.write_json("/not/registered", {}, 0)
    got = list(iter_json(path, topics="/sim/truth"))
    assert [t for _, t, _ in got] == [0, 500_000_000, 1_000_000_000, 1_500_000_000,
                                      2_000_000_000, 9_000_000_000]  # fmt: skip
    assert got[1][2] == {"t": 0.5, "soc": [0.8, None]}  # NaN is not JSON: written as null
    everything = list(iter_json(path))
    assert {topic for topic, _, _ in everything} == {"/sim/truth", "/can/can0"}
    # frames come first (t = 1 s) once sorted by log time with the truth records
    assert [t for _, t, _ in everything] == sorted(t for _, t, _ in everything)
    reader = McapReader(path)
    assert len(list(reader)) == 3
    assert reader.metadata == {"run": {"scenario": "case1.toml", "seed": "7"}}
    with open(path, "rb") as f:
        meta = list(mcap_reader.make_reader(f).iter_metadata())
    assert [(m.name, m.metadata) for m in meta] == [
        ("run", {"scenario": "case1.toml", "seed": "7"})
    ]


def test_mcap_log_is_finished_after_ctrl_c(tmp_path):
    path = tmp_path / "interrupted.mcap"
    with pytest.raises(KeyboardInterrupt), McapLog(path) as log:
        for msg in numbered_frames(100):
            log.write_frame(msg)
        raise KeyboardInterrupt
    reader = McapReader(path)
    assert len(list(reader)) == 100
    assert reader.truncated is False
    with pytest.raises(ValueError, match="closed"):
        log.write_frame(numbered_frames(1)[0])


def test_slow_topic_reaches_the_disk_within_chunk_seconds(tmp_path):
    path = tmp_path / "slow.mcap"
    log = McapLog(path, chunk_seconds=0.05)
    try:
        log.write_frame(numbered_frames(1)[0])
        time.sleep(0.1)
        log.write_frame(numbered_frames(2)[1])  # the old chunk is closed and flushed here
        reader = McapReader(path)
        assert len(list(reader)) >= 1
        assert reader.truncated is True
    finally:
        log.close()
    assert len(list(McapReader(path))) == 2


def test_a_damaged_chunk_is_skipped_and_the_rest_read(tmp_path):
    frames = numbered_frames(3000)
    path = tmp_path / "full.mcap"
    write_mcap(path, frames, chunk_size=16 * 1024)
    with open(path, "rb") as f:
        chunks = mcap_reader.make_reader(f).get_summary().chunk_indexes
    k = len(chunks) // 2
    data = bytearray(path.read_bytes())
    data[chunks[k].chunk_start_offset + chunks[k].chunk_length - 20] ^= 0xFF  # in its zstd data
    (tmp_path / "bad.mcap").write_bytes(bytes(data))
    reader = McapReader(tmp_path / "bad.mcap")
    back = list(reader)
    [damage] = reader.damaged  # skipped with a warning (bus_sim/mcaplog/salvage.py)
    assert reader.truncated is False and damage.offset == chunks[k].chunk_start_offset
    ci = chunks[k]
    kept = [
        m for m in frames if not ci.message_start_time <= m.timestamp * 1e9 <= ci.message_end_time
    ]
    assert len(back) == len(kept) == len(frames) - damage.messages
    assert all(a.equals(b, timestamp_delta=None) for a, b in zip(back, kept))


class _Pipe:
    """A binary stream that cannot seek (as a pipe)."""

    def __init__(self, data: bytes) -> None:
        self._data = data
        self._pos = 0

    def seekable(self) -> bool:
        return False

    def read(self, n: int = -1) -> bytes:
        end = len(self._data) if n < 0 else self._pos + n
        out = self._data[self._pos : end]
        self._pos += len(out)
        return out


def test_a_stream_that_cannot_seek_is_read_front_to_back(tmp_path):
    frames = numbered_frames(3000)
    write_mcap(tmp_path / "s.mcap", frames, chunk_size=16 * 1024)
    reader = McapReader(_Pipe((tmp_path / "s.mcap").read_bytes()))
    back = list(reader)
    assert reader.truncated is False
    assert all(a.equals(b, timestamp_delta=None) for a, b in zip(back, frames, strict=True))


def test_a_finished_file_of_another_writer_without_chunks_is_read(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "unchunked.mcap"
    frames = numbered_frames(50)
    with open(path, "wb") as f:
        writer = Writer(f, use_chunking=False)
        writer.start()
        schema = writer.register_schema(
            CAN_FRAME_SCHEMA_NAME, "jsonschema", json.dumps(CAN_FRAME_SCHEMA).encode()
        )
        channel = writer.register_channel("/can/can0", "json", schema)
        for msg in frames:
            body = {name: getattr(msg, name) for name in FIELDS if name != "data"}
            body.update(timestamp=msg.timestamp, channel=msg.channel,
                        data=__import__("base64").b64encode(bytes(msg.data)).decode())  # fmt: skip
            t = round(msg.timestamp * 1e9)
            writer.add_message(channel, t, json.dumps(body).encode(), t)
        writer.finish()
    reader = McapReader(path)
    back = list(reader)
    assert reader.truncated is False
    assert all(a.equals(b, timestamp_delta=None) for a, b in zip(back, frames, strict=True))


def test_the_former_mcap_can_module_warns_and_hands_on_mcaplog():
    import importlib

    import bus_sim.mcaplog as mcaplog

    sys.modules.pop("bus_sim.mcap_can", None)
    with pytest.warns(DeprecationWarning, match="import from bus_sim.mcaplog"):
        old = importlib.import_module("bus_sim.mcap_can")
    assert old.McapReader is mcaplog.McapReader and old.__all__ == mcaplog.__all__
