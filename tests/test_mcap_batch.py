"""The compact MCAP form of CAN frames: ``bess_hil.CanFrameBatch`` (``frames_per_message`` > 1).

Same information as ``bess_hil.CanFrame`` (exact round trip, timestamps included), readable by
the ``mcap`` package, no larger than python-can's BLF on the benchmark's frames.
"""

from __future__ import annotations

import base64
import json
import math
import sys
from pathlib import Path

import can
import pytest

from bus_sim.mcaplog import (
    CAN_FRAME_BATCH_SCHEMA,
    CAN_FRAME_BATCH_SCHEMA_NAME,
    FLAG_BITS,
    McapLog,
    McapReader,
    McapWriter,
)

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))
from bench_mcap import make_frames  # noqa: E402
from test_mcap_plugin import sample_frames  # noqa: E402

mcap_reader = pytest.importorskip("mcap.reader")


def write(path, frames, n=256, **kwargs):
    with McapWriter(path, frames_per_message=n, **kwargs) as writer:
        for msg in frames:
            writer.on_message_received(msg)


def same(a: can.Message, b: can.Message) -> bool:
    return (
        a.equals(b)  # timestamp exactly, channel, flags, dlc, data
        and type(b.timestamp) is float
        and a.channel == b.channel
        and a.is_rx == b.is_rx
        and a.dlc == b.dlc
    )


@pytest.mark.parametrize("n", [2, 4, 256])
def test_round_trip_is_exact(tmp_path, n):
    frames = sample_frames()
    write(tmp_path / "b.mcap", frames, n)
    back = list(McapReader(tmp_path / "b.mcap"))
    assert len(back) == len(frames)
    assert all(same(a, b) for a, b in zip(frames, back, strict=True))


def test_timestamps_that_ns_cannot_hold_are_kept_exactly(tmp_path):
    # bess-hil run logs: simulated time from 0 with sub-ns float digits; also 0, negative, nan
    stamps = [0.0, 1e-10, 0.000288, 23950.00216, 23950.002448, -1.25, 5.0, 1e12 + 0.5]
    frames = [
        can.Message(timestamp=t, arbitration_id=0x181, is_extended_id=False, data=b"\x01")
        for t in stamps
    ]
    frames.append(can.Message(timestamp=math.nan, arbitration_id=0x182, is_extended_id=False))
    write(tmp_path / "t.mcap", frames)
    back = list(McapReader(tmp_path / "t.mcap"))
    # one batch (one channel): the frames in the order written, every timestamp exactly;
    # non-finite becomes 0.0, as bess_hil.CanFrame writes it
    assert [m.timestamp for m in back] == [*stamps, 0.0]
    assert all(type(m.timestamp) is float for m in back)


def test_channel_none_int_and_channel_changes_keep_the_order(tmp_path):
    frames = [
        can.Message(timestamp=1.0 + i * 0.001, arbitration_id=i, data=bytes([i]), channel=ch)
        for i, ch in enumerate([None, None, 3, 3, "can1", None, 3, "can1", "can1"])
    ]
    write(tmp_path / "c.mcap", frames)
    back = list(McapReader(tmp_path / "c.mcap"))
    assert [m.arbitration_id for m in back] == list(range(len(frames)))
    assert [m.channel for m in back] == [m.channel for m in frames]
    only3 = McapReader(tmp_path / "c.mcap", channels="3")
    assert [m.arbitration_id for m in only3] == [2, 3, 6]


def decode_batch(body: dict, log_time: int) -> list[dict]:
    """The documented rule, with json and base64 only (what another reader would do)."""
    n = len(body["arbitration_id"])
    sizes = body.get("size", body["dlc"])
    data = base64.b64decode(body["data"])
    if "timestamp" in body:
        stamps = body["timestamp"]
    else:
        stamps, t = [], log_time
        for dt in body["dt_ns"]:
            t += dt
            stamps.append(t / 1_000_000_000)
    out, pos = [], 0
    for i in range(n):
        frame = {name: bool(body["flags"][i] & bit) for name, bit in FLAG_BITS.items()}
        frame.update(
            timestamp=stamps[i],
            arbitration_id=body["arbitration_id"][i],
            dlc=body["dlc"][i],
            data=data[pos : pos + sizes[i]],
            channel=body["channel"],
        )
        pos += sizes[i]
        out.append(frame)
    return out


def test_file_is_standard_mcap_and_the_schema_is_as_documented(tmp_path):
    frames = [m for _ in range(40) for m in sample_frames()]
    for i, m in enumerate(frames):
        m.timestamp += i  # keep them in time order
    write(tmp_path / "s.mcap", frames, 16)
    decoded = []
    with open(tmp_path / "s.mcap", "rb") as f:
        reader = mcap_reader.make_reader(f)
        summary = reader.get_summary()
        assert {s.name for s in summary.schemas.values()} == {CAN_FRAME_BATCH_SCHEMA_NAME}
        assert json.loads(next(iter(summary.schemas.values())).data) == CAN_FRAME_BATCH_SCHEMA
        assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            assert message.log_time == message.publish_time
            body = json.loads(message.data)
            assert set(CAN_FRAME_BATCH_SCHEMA["required"]) <= set(body)
            assert channel.topic == f"/can/{body['channel']}"
            decoded += decode_batch(body, message.log_time)
    decoded.sort(key=lambda d: d["timestamp"])
    assert len(decoded) == len(frames)
    for d, m in zip(decoded, frames, strict=True):
        assert d["timestamp"] == m.timestamp
        assert d["arbitration_id"] == m.arbitration_id and d["dlc"] == m.dlc
        assert d["data"] == bytes(m.data) and d["channel"] == m.channel
        assert d["is_fd"] == m.is_fd and d["is_rx"] == m.is_rx
        assert d["is_remote_frame"] == m.is_remote_frame
        assert d["is_error_frame"] == m.is_error_frame
        assert d["bitrate_switch"] == m.bitrate_switch
        assert d["error_state_indicator"] == m.error_state_indicator
        assert d["is_extended_id"] == m.is_extended_id


def test_can_logger_takes_the_option(tmp_path):
    path = tmp_path / "l.mcap"
    logger = can.Logger(str(path), frames_per_message=64)
    for msg in sample_frames():
        logger.on_message_received(msg)
    logger.stop()
    with open(path, "rb") as f:
        schemas = mcap_reader.make_reader(f).get_summary().schemas.values()
    assert {s.name for s in schemas} == {CAN_FRAME_BATCH_SCHEMA_NAME}
    assert len(list(can.LogReader(str(path)))) == len(sample_frames())


def test_a_cut_file_reads_up_to_its_last_chunk(tmp_path):
    frames = [
        can.Message(timestamp=100 + i * 0.001, arbitration_id=0x181, is_extended_id=False,
                    data=i.to_bytes(8, "little"), channel="can0")
        for i in range(20_000)
    ]  # fmt: skip
    path = tmp_path / "full.mcap"
    write(path, frames, 64, chunk_size=16 * 1024)
    data = path.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    reader = McapReader(tmp_path / "cut.mcap")
    back = list(reader)
    assert reader.truncated and 0 < len(back) < len(frames)
    assert [int.from_bytes(m.data, "little") for m in back] == list(range(len(back)))


def test_mcap_log_writes_the_compact_form_beside_json_topics(tmp_path):
    path = tmp_path / "log.mcap"
    with McapLog(path, frames_per_message=8) as log:
        log.add_metadata("run", {"mode": "test"})
        ch = log.add_channel("/sim/x", "x", {"type": "object"})
        for m in sample_frames():
            log.write_frame(m)
            log.write_json(ch, {"t": m.timestamp}, round(m.timestamp * 1e9))
    reader = McapReader(path)
    back = list(reader)
    assert all(same(a, b) for a, b in zip(sample_frames(), back, strict=True))
    assert reader.metadata["run"] == {"mode": "test"}


@pytest.mark.parametrize("payload", ["random", "signals"])
def test_no_larger_than_blf_on_the_benchmark_frames(tmp_path, payload):
    frames = make_frames(50_000, payload)
    with can.BLFWriter(str(tmp_path / "x.blf")) as w:
        for m in frames:
            w.on_message_received(m)
    write(tmp_path / "x.mcap", frames)
    blf = (tmp_path / "x.blf").stat().st_size
    ours = (tmp_path / "x.mcap").stat().st_size
    assert ours <= blf, (ours / len(frames), blf / len(frames))
    assert all(same(a, b) for a, b in zip(frames, McapReader(tmp_path / "x.mcap"), strict=True))
