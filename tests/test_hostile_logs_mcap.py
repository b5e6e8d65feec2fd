"""Crafted MCAP logs: every command that reads one ends in a result, a counted warning or one
line on stderr (exit 2), never a traceback.

The inputs are written here with the ``mcap`` package (small files in ``tmp_path``): compact
batches whose ``dt_ns`` take a frame before time 0, ``/can`` topics in another message encoding
than JSON, arbitration ids no CAN bus carries (which crashed the BLF writer of ``bess-hil
export``), scenario metadata without its text (a ``KeyError`` traceback in ``rerun``), and an
adversarial pass over damaged files, records and metadata (``ADVERSARIAL``).
"""

from __future__ import annotations

import json
import logging
import random
import struct

import pytest
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from bus_sim.cli import main
from bus_sim.mcaplog import McapReader
from bus_sim.mcaplog.schema import (
    CAN_FRAME_BATCH_SCHEMA,
    CAN_FRAME_BATCH_SCHEMA_NAME,
    CAN_FRAME_SCHEMA,
    CAN_FRAME_SCHEMA_NAME,
)

S = 1_000_000_000  # ns


# -- crafting ----------------------------------------------------------------------------------


def craft(path, messages, *, encoding="json", batch=False, topic="/can/can0", metadata=None):
    """An MCAP file of ``messages`` ((log time ns, dict or bytes) on ``topic``)."""
    name, schema = (
        (CAN_FRAME_BATCH_SCHEMA_NAME, CAN_FRAME_BATCH_SCHEMA)
        if batch
        else (CAN_FRAME_SCHEMA_NAME, CAN_FRAME_SCHEMA)
    )
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="crafted")
        sid = w.register_schema(name, "jsonschema", json.dumps(schema).encode())
        cid = w.register_channel(topic, encoding, sid)
        for log_time, payload in messages:
            data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
            w.add_message(cid, log_time, data, log_time)
        for record, fields in (metadata or {}).items():
            w.add_metadata(record, fields)
        w.finish()
    return path


def frame(aid=0x100, ext=False, t=1.0, data="AAAAAAAAAAA=", dlc=8, **fields):
    """A ``bess_hil.CanFrame`` object (fields as our writer orders them)."""
    d = {
        "channel": "can0", "is_extended_id": ext, "is_remote_frame": False,
        "is_error_frame": False, "is_fd": False, "bitrate_switch": False,
        "error_state_indicator": False, "is_rx": True, "dlc": dlc, "arbitration_id": aid,
        "timestamp": t, "data": data,
    }  # fmt: skip
    d.update(fields)
    return d


def batch(dt_ns, ids=None, flags=None, dlcs=None, data="", **fields):
    """A ``bess_hil.CanFrameBatch`` object (empty payloads unless given)."""
    n = len(dt_ns)
    d = {
        "channel": "can0", "dt_ns": dt_ns, "arbitration_id": ids or [0x100] * n,
        "flags": flags or [64] * n, "dlc": dlcs or [0] * n, "data": data,
    }  # fmt: skip
    d.update(fields)
    return d


def rewrite(src, dst, metadata=None, attachments=None, extra=()):
    """Copy the MCAP ``src`` to ``dst`` record by record, with ``metadata`` records replaced
    (``None`` drops one), ``attachments`` data replaced and ``extra`` messages
    ((topic, log time, bytes)) on new JSON topics."""
    with open(src, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        atts = [(a.name, a.media_type, a.data, a.log_time) for a in reader.iter_attachments()]
        msgs = list(reader.iter_messages(log_time_order=False))
    for name, fields in (metadata or {}).items():
        if fields is None:
            meta.pop(name, None)
        else:
            meta[name] = fields
    with open(dst, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="crafted")
        sids = {
            sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()
        }
        cids = {
            cid: w.register_channel(c.topic, c.message_encoding, sids.get(c.schema_id, 0), c.metadata)
            for cid, c in summary.channels.items()
        }  # fmt: skip
        for name, media, data, log_time in atts:
            data = (attachments or {}).get(name, data)
            w.add_attachment(
                create_time=0, log_time=log_time, name=name, media_type=media, data=data
            )
        for name, fields in meta.items():
            w.add_metadata(name, fields)
        for _, channel, m in msgs:
            w.add_message(cids[channel.id], m.log_time, m.data, m.publish_time)
        extra_ids = {}
        for topic, log_time, data in extra:
            if topic not in extra_ids:
                extra_ids[topic] = w.register_channel(topic, "json", 0)
            w.add_message(extra_ids[topic], log_time, data, log_time)
        w.finish()
    return dst


def records(data: bytes):
    """``(offset, opcode, length)`` of the top-level records after the magic."""
    pos, out = 8, []
    while pos + 9 <= len(data):
        opcode = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        out.append((pos, opcode, length))
        if opcode == Opcode.FOOTER:
            break
        pos += 9 + length
    return out


def first(data: bytes, opcode: int) -> tuple[int, int]:
    return next((pos, length) for pos, op, length in records(data) if op == opcode)


@pytest.fixture(scope="module")
def run_log(tmp_path_factory):
    """A real run log: Case 1 cut to 0.05 h (19 ticks, 263 frames, about 50 kB)."""
    from bus_sim.runners import run_in_loop
    from hil_scenarios import shipped
    from hil_scenarios.loader import load_scenario
    from hil_scenarios.variants import cut_duration

    path = tmp_path_factory.mktemp("hostile_logs") / "small.mcap"
    run_in_loop(cut_duration(load_scenario(str(shipped("case1"))), 0.05), str(path))
    return path


def _one_line_error(err: str) -> bool:
    errors = [line for line in err.splitlines() if line.startswith("bess-hil: error:")]
    return len(errors) == 1 and "Traceback" not in err


#: The skip reasons of bus_sim/mcaplog/codec.py, by a part of their text.
BAD_DT, BAD_ID, BAD_SIZE, BAD_TIME = (
    "dt_ns takes",
    "arbitration id out of range",
    "payload longer",
    "timestamp not",
)


def _skipped(reader, reason):
    return sum(n for (_, _, why), n in reader.skips.counts.items() if reason in why)


# -- defect 4: crafted frames pass silently ---------------------------------------------------


def test_a_batch_whose_dt_ns_take_a_frame_before_time_zero_is_skipped_and_counted(tmp_path, caplog):
    path = craft(tmp_path / "negdt.mcap", [(2 * S, batch([0, -5 * S, 1000]))], batch=True)
    caplog.set_level(logging.WARNING, logger="bus_sim.mcaplog")
    reader = McapReader(str(path))
    frames = list(reader)
    # before: three frames, the second at -3 s and the third 1 us later, without a word
    assert frames == []
    assert _skipped(reader, BAD_DT) == 1
    assert "dt_ns takes a frame time outside" in caplog.text and "negdt.mcap" in caplog.text


def test_a_negative_dt_ns_inside_the_log_is_a_frame_written_out_of_order_and_kept(tmp_path):
    # McapLog(frames_per_message=256) writes it for frames handed over out of time order
    path = craft(tmp_path / "order.mcap", [(2 * S, batch([0, -S, 1000]))], batch=True)
    reader = McapReader(str(path))
    assert [m.timestamp for m in reader] == [2.0, 1.0, 1.000001]
    assert reader.skips.total() == 0


def test_a_can_topic_in_another_message_encoding_is_counted_not_passed_over(tmp_path, caplog):
    path = craft(tmp_path / "cbor.mcap", [(S, frame()), (2 * S, frame(t=2.0))], encoding="cbor")
    caplog.set_level(logging.WARNING, logger="bus_sim.mcaplog")
    reader = McapReader(str(path))
    assert list(reader) == []
    assert reader.skips.total() == 2
    assert "/can/can0" in caplog.text and "'cbor'" in caplog.text  # before: no word at all
    assert "2 messages skipped in all" in caplog.text


OUT_OF_RANGE_IDS = [
    pytest.param(0x800, False, id="standard-0x800"),
    pytest.param(0x20000000, True, id="extended-0x20000000"),
    pytest.param(2**40, True, id="extended-2**40"),
    pytest.param(-1, False, id="negative"),
]


@pytest.mark.parametrize(("aid", "ext"), OUT_OF_RANGE_IDS)
@pytest.mark.parametrize("form", ["frame", "batch"])
def test_an_arbitration_id_no_bus_carries_is_skipped_and_export_writes_the_rest(
    tmp_path, capsys, caplog, aid, ext, form
):
    good = frame(0x181, t=1.0, data="AQ==", dlc=1)
    if form == "frame":
        messages = [(S, good), (S + 1, frame(aid, ext=ext, t=1.5, data="Ag==", dlc=1))]
        path = craft(tmp_path / "ids.mcap", messages)
    else:
        body = batch([0, S // 2], ids=[0x181, aid], flags=[64, 65 if ext else 64], dlcs=[1, 1],
                     data="AQI=")  # fmt: skip
        path = craft(tmp_path / "ids.mcap", [(S, body)], batch=True)
    caplog.set_level(logging.WARNING, logger="bus_sim.mcaplog")
    # before: 2**40 and -1 crashed python-can's BLF writer (struct.error), 0x800 and
    # 0x20000000 were written as they were
    assert main(["export", str(path), str(tmp_path / "out.blf")]) == 0
    assert "export: 1 frames written" in capsys.readouterr().err
    assert "arbitration id out of range" in caplog.text
    reader = McapReader(str(path))
    assert [m.arbitration_id for m in reader] == [0x181]
    assert _skipped(reader, BAD_ID) == 1


def test_many_bad_frames_cost_two_lines_not_one_each(tmp_path, caplog):
    messages = [(S + i, frame(0x900 + i, t=1.0 + i * 1e-3)) for i in range(50)]
    path = craft(tmp_path / "many.mcap", messages)
    caplog.set_level(logging.WARNING, logger="bus_sim.mcaplog")
    assert list(McapReader(str(path))) == []
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2 and "50 frames skipped in all" in lines[1]


# -- defect 5: scenario metadata without its text ---------------------------------------------


def test_rerun_of_a_log_whose_scenario_record_has_no_text_is_one_line(run_log, tmp_path, capsys):
    meta = McapReader(str(run_log)).metadata
    scenario = {k: v for k, v in meta["scenario"].items() if k != "text"}
    bad = rewrite(run_log, tmp_path / "notext.mcap", metadata={"scenario": scenario})
    assert main(["rerun", str(bad), "-q"]) == 2  # before: KeyError: 'text', a traceback
    err = capsys.readouterr().err
    assert _one_line_error(err)
    assert "metadata record 'scenario' has no field 'text'" in err and "notext.mcap" in err


def test_rerun_of_a_log_with_an_unknown_estimator_in_its_run_record_is_one_line(
    run_log, tmp_path, capsys
):
    meta = McapReader(str(run_log)).metadata
    bad = rewrite(run_log, tmp_path / "est.mcap",
                  metadata={"run": {**meta["run"], "estimator": "bogus"}})  # fmt: skip
    assert main(["rerun", str(bad), "-q"]) == 2  # before: ValueError, a traceback
    err = capsys.readouterr().err
    assert _one_line_error(err) and "run.estimator = 'bogus'" in err


def test_report_of_a_log_whose_scenario_record_has_no_text_is_one_line(run_log, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    meta = McapReader(str(run_log)).metadata
    scenario = {k: v for k, v in meta["scenario"].items() if k != "text"}
    bad = rewrite(run_log, tmp_path / "notext.mcap", metadata={"scenario": scenario})
    assert main(["report", str(bad), "-o", str(tmp_path / "rep")]) == 2
    assert _one_line_error(capsys.readouterr().err)


# -- the adversarial pass -----------------------------------------------------------------------


def _flip(data: bytes, pos: int) -> bytes:
    return data[:pos] + bytes([data[pos] ^ 0xFF]) + data[pos + 1 :]


def _set_length(data: bytes, pos: int, length: int) -> bytes:
    return data[: pos + 1] + struct.pack("<Q", length) + data[pos + 9 :]


def _chunk_field(data: bytes, offset_in_body: int, value: bytes) -> bytes:
    pos, _ = first(data, Opcode.CHUNK)
    at = pos + 9 + offset_in_body
    return data[:at] + value + data[at + len(value) :]


def _footer(data: bytes, summary_start: int) -> bytes:
    pos, _ = first(data, Opcode.FOOTER)
    return data[: pos + 9] + struct.pack("<Q", summary_start) + data[pos + 17 :]


def _compression(data: bytes, name: bytes) -> bytes:
    # chunk body: start u64, end u64, uncompressed size u64, crc u32, compression (u32 + text)
    pos, length = first(data, Opcode.CHUNK)
    body = data[pos + 9 : pos + 9 + length]
    (n,) = struct.unpack_from("<I", body, 28)
    new = body[:28] + struct.pack("<I", len(name)) + name + body[32 + n :]
    return (
        data[:pos]
        + bytes([Opcode.CHUNK])
        + struct.pack("<Q", len(new))
        + new
        + data[pos + 9 + length :]
    )


#: name -> how to make the input from the small run log's bytes (``bytes``) or its path
#: (``path``, returning the metadata / attachments / extra messages of a rewrite).
FILE_DAMAGE = {
    "empty": lambda d: b"",
    "wrong-magic": lambda d: b"\x89MCAP1\r\n" + d[8:],
    "magic-only": lambda d: d[:8],
    "cut-inside-magic": lambda d: d[:4],
    "magic-then-garbage": lambda d: d[:8] + random.Random(1).randbytes(300),
    "cut-at-10%": lambda d: d[: len(d) // 10],
    "cut-at-50%": lambda d: d[: len(d) // 2],
    "cut-at-90%": lambda d: d[: len(d) * 9 // 10],
    "chunk-bad-crc": lambda d: _flip(d, first(d, Opcode.CHUNK)[0] + 80),
    "chunk-length-2**63": lambda d: _set_length(d, first(d, Opcode.CHUNK)[0], 2**63),
    "chunk-length-one-short": lambda d: _set_length(d, *(lambda p: (p[0], p[1] - 1))(first(d, Opcode.CHUNK))),
    "header-length-2**63": lambda d: _set_length(d, 8, 2**63),
    "chunk-uncompressed-size-2**40": lambda d: _chunk_field(d, 16, struct.pack("<Q", 2**40)),
    "chunk-compression-brotli": lambda d: _compression(d, b"brotli"),
    "chunk-opcode-garbage": lambda d: _flip(d, first(d, Opcode.CHUNK)[0]),
    "summary-start-beyond-eof": lambda d: _footer(d, len(d) * 4),
    "summary-start-into-the-data": lambda d: _footer(d, 8),
    "trailing-magic-missing": lambda d: d[:-8] + b"GARBAGE!",
    "file-twice": lambda d: d + d,
    "every-32nd-byte-flipped": lambda d: bytes(b ^ 0x55 if i % 32 == 31 else b for i, b in enumerate(d)),
}  # fmt: skip

_DEEP = b"[" * 100_000 + b"]" * 100_000

FRAME_INPUTS = {
    "json-depth-bomb": ([(S, _DEEP)], {}),
    "empty-object": ([(S, {})], {}),
    "id-true": ([(S, frame(True))], {}),
    "id-float": ([(S, frame(256.5))], {}),
    "flag-as-string": ([(S, frame(is_rx="false"))], {}),
    "channel-an-object": ([(S, frame(channel={"a": 1}))], {}),
    "timestamp-nan": ([(S, json.dumps(frame()).replace("1.0,", "NaN,", 1).encode())], {}),
    "timestamp-infinity": ([(S, json.dumps(frame()).replace("1.0,", "Infinity,", 1).encode())], {}),
    "timestamp-1e300": ([(S, frame(t=1.0)), (S + 1, frame(t=1e300))], {}),
    "data-not-base64": ([(S, frame(data="!!!!"))], {}),
    "data-300-bytes": ([(S, frame(data="A" * 400))], {}),
    "dlc-minus-one": ([(S, frame(dlc=-1))], {}),
    "dlc-99": ([(S, frame(dlc=99))], {}),
    "not-json": ([(S, b"\xff\xfe not json")], {}),
    "a-json-list": ([(S, b"[1,2,3]")], {}),
    "batch-columns-of-strings": ([(S, batch([0], ids=["x"]))], {"batch": True}),
    "batch-flags-mask-200": ([(S, batch([0], flags=[200]))], {"batch": True}),
    "batch-flags-mask-negative": ([(S, batch([0], flags=[-1]))], {"batch": True}),
    "batch-columns-of-different-lengths": ([(S, batch([0, 1], ids=[1]))], {"batch": True}),
    "batch-data-not-the-sizes": ([(S, batch([0], dlcs=[8], data="AQ=="))], {"batch": True}),
    "batch-dt-ns-2**70": ([(S, batch([0, 2**70]))], {"batch": True}),
    "batch-timestamps-nan": ([(S, json.dumps(batch([0], timestamp=[0.5])).replace("0.5", "NaN").encode())], {"batch": True}),
    "batch-dlc-negative": ([(S, batch([0], dlcs=[-3]))], {"batch": True}),
    "batch-size-1000": ([(S, batch([0], dlcs=[0], size=[1000], data="AA=="))], {"batch": True}),
    "batch-depth-bomb": ([(S, _DEEP)], {"batch": True}),
}  # fmt: skip


METADATA_INPUTS = {
    "scenario-without-text": ("scenario", lambda r: {k: v for k, v in r.items() if k != "text"}),
    "no-scenario-record": ("scenario", lambda r: None),
    "scenario-text-not-toml": ("scenario", lambda r: {**r, "text": "\x00 [[[ not toml"}),
    "format-version-abc": ("bess_hil.log", lambda r: {**r, "format_version": "abc"}),
    "format-version-999": ("bess_hil.log", lambda r: {**r, "format_version": "999"}),
    "files-not-json": ("bess_hil.log", lambda r: {**r, "files": "{{{"}),
    "files-a-missing-attachment": ("bess_hil.log", lambda r: {**r, "files": '{"x.csv": "scenario/x.csv"}'}),
    "no-log-record-and-no-text": ("bess_hil.log", lambda r: None),
    "run-estimator-bogus": ("run", lambda r: {**r, "estimator": "bogus"}),
    "run-duration-nan": ("run", lambda r: {**r, "duration_h": "nan"}),
    "run-duration-1e9": ("run", lambda r: {**r, "duration_h": "1e9"}),
}  # fmt: skip

OTHER_INPUTS = {
    "scenario-attachment-garbage": {"attachments": {"scenario/case1.toml": b"\xff\xfe [[["}},
    "events-a-json-list": {"extra": [("/sim/events", S, b"[1, 2]")]},
    "events-a-number": {"extra": [("/sim/events", S, b"5")]},
    "events-depth-bomb": {"extra": [("/sim/events", S, _DEEP)]},
    "events-not-json": {"extra": [("/sim/events", S, b"{oops")]},
    "node-state-a-string": {"extra": [("/node/state", S, b'"x"')]},
}

#: Inputs a command still fails on, outside the files of this change (exact: strict xfail).
KNOWN_GAPS: dict = {}  # none left: export turns a writer's error into one line

ADVERSARIAL = (
    [pytest.param("file", k, id=f"file-{k}") for k in FILE_DAMAGE]
    + [pytest.param("frame", k, id=f"frame-{k}", marks=KNOWN_GAPS.get(k, ())) for k in FRAME_INPUTS]
    + [pytest.param("metadata", k, id=f"metadata-{k}") for k in METADATA_INPUTS]
    + [pytest.param("other", k, id=f"log-{k}") for k in OTHER_INPUTS]
)


def _make(kind: str, key: str, run_log, tmp_path):
    path = tmp_path / f"{key}.mcap"
    if kind == "file":
        path.write_bytes(FILE_DAMAGE[key](run_log.read_bytes()))
    elif kind == "frame":
        messages, options = FRAME_INPUTS[key]
        craft(path, messages, **options)
    elif kind == "metadata":
        record, change = METADATA_INPUTS[key]
        meta = McapReader(str(run_log)).metadata
        rewrite(run_log, path, metadata={record: change(dict(meta.get(record, {})))})
    else:
        rewrite(run_log, path, **OTHER_INPUTS[key])
    return path


@pytest.mark.parametrize(("kind", "key"), ADVERSARIAL)
def test_every_crafted_log_ends_in_a_result_or_one_line(kind, key, run_log, tmp_path, capsys):
    path = _make(kind, key, run_log, tmp_path)
    for command in (["export", str(path), str(tmp_path / "out.blf")],
                    ["export", str(path), str(tmp_path / "out.asc")],
                    ["rerun", str(path), "-q"]):  # fmt: skip
        code = main(command)  # an uncaught exception fails the test here
        err = capsys.readouterr().err
        assert code in (0, 1, 2), (command, code, err)
        assert "Traceback" not in err, err
        if code == 2:
            assert _one_line_error(err), err


def test_the_adversarial_pass_has_at_least_thirty_inputs():
    assert len(ADVERSARIAL) >= 30


@pytest.mark.parametrize(
    ("key", "reason"),
    [("timestamp-nan", BAD_TIME), ("data-300-bytes", BAD_SIZE), ("batch-dt-ns-2**70", BAD_DT)],
)
def test_a_skipped_frame_is_counted_by_its_reason(key, reason, run_log, tmp_path):
    reader = McapReader(str(_make("frame", key, run_log, tmp_path)))
    assert list(reader) == []
    assert _skipped(reader, reason) == 1
