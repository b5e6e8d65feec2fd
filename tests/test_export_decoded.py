"""bess-hil export LOG out.csv --decoded: one row per decoded frame, through the codec."""

from __future__ import annotations

import csv

import can
import pytest

from bus_sim.cli import main
from bus_sim.mcaplog import McapWriter
from bus_sim.tools.decoded_csv import COLUMNS
from dbc.codec import get_codec


def two_ticks() -> list[can.Message]:
    """Ticks 0 and 1 of a 2-node bus as the lockstep clock logs them, plus bad frames."""
    c = get_codec()
    frames = []
    for k in (0, 1):
        frames += [
            c.encode("Meas", 1, {"SoC": 0.8, "Load": 0.06}, counter=k),
            c.encode("Meas", 2, {"SoC": 0.7, "Load": 0.07}, counter=k),
            c.encode("Sync", None, {"Tick": k, "PeriodMs": 10000}),
            c.encode("Est", 1, {"PowerEstimate": 0.065, "SocEstimate": 0.75}, counter=k),
            c.encode("Est", 2, {"PowerEstimate": 0.065, "SocEstimate": 0.75}, counter=k),
            c.encode("Cmd", 1, {"PowerSetpoint": 0.07, "Mode": 1}, counter=k),
            c.encode("Cmd", 2, {"PowerSetpoint": 0.06, "Mode": 1}, counter=k),
        ]
    diag = c.encode(
        "Diag",
        1,
        {
            "MaxXiPower": None,
            "MaxXiSoc": 0.25,
            "FunnelViolations": 0,
            "DroppedFrames": 2,
            "Neighbours": 1,
        },
        counter=0,
    )
    frames.insert(7, diag)  # in tick 0, after the node frames
    bad_crc = c.encode("Est", 2, {"PowerEstimate": 0.1, "SocEstimate": 0.5}, counter=3)
    bad_crc.data[0] ^= 0xFF
    frames.insert(8, bad_crc)
    frames.insert(9, can.Message(arbitration_id=0x555, data=b"\x00", is_extended_id=False))
    frames.insert(10, c.encode("Sync", None, {"Tick": 900, "PeriodMs": 10000}))  # out of sequence
    for i, m in enumerate(frames):
        m.timestamp = 100.0 + i * 0.001
        m.channel = "can0"
    return frames


@pytest.fixture
def log(tmp_path):
    path = tmp_path / "run.mcap"
    with McapWriter(path) as w:
        for m in two_ticks():
            w.on_message_received(m)
    return path


def read_rows(path):
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == COLUMNS
        return list(reader)


def test_one_row_per_decoded_frame(tmp_path, log, capsys):
    out = tmp_path / "sig.csv"
    assert main(["export", str(log), str(out), "--decoded"]) == 0
    err = capsys.readouterr().err
    assert "15 decoded frames" in err
    assert "bad_crc 1" in err and "unknown_id 1" in err and "sync_ahead 1" in err
    rows = read_rows(out)
    assert [(r["message"], r["node"], r["tick"]) for r in rows[:8]] == [
        ("Meas", "1", "0"),
        ("Meas", "2", "0"),
        ("Sync", "", "0"),
        ("Est", "1", "0"),
        ("Est", "2", "0"),
        ("Cmd", "1", "0"),
        ("Cmd", "2", "0"),
        ("Diag", "1", "0"),
    ]
    # tick 1's Meas frames come before its Sync and still belong to tick 1
    assert [(r["message"], r["tick"]) for r in rows[8:11]] == [
        ("Meas", "1"),
        ("Meas", "1"),
        ("Sync", "1"),
    ]
    assert len(rows) == 15
    meas = rows[0]
    assert float(meas["time_s"]) == 100.0
    assert (meas["SoC"], meas["Load"], meas["counter"]) == ("0.8", "0.06", "0")
    assert meas["PowerEstimate"] == "" and meas["Tick"] == ""  # other messages' signals
    assert (rows[2]["Tick"], rows[2]["PeriodMs"]) == ("0", "10000")
    assert (rows[5]["PowerSetpoint"], rows[5]["Mode"]) == ("0.07", "1")
    diag = rows[7]
    assert diag["MaxXiPower"] == ""  # SNA
    assert (diag["MaxXiSoc"], diag["DroppedFrames"], diag["Neighbours"]) == ("0.25", "2", "1")
    assert diag["NodeState"] == "" and diag["counter"] == "0"


def test_decoded_export_reads_other_formats_and_filters(tmp_path, log, capsys):
    blf = tmp_path / "run.blf"
    assert main(["export", str(log), str(blf)]) == 0
    out = tmp_path / "est.csv"
    assert main(["export", str(blf), str(out), "--decoded", "--id-filter", "0x180:0x780"]) == 0
    rows = read_rows(out)
    assert [(r["message"], r["node"], r["tick"]) for r in rows] == [
        ("Est", "1", "0"),
        ("Est", "2", "0"),
        ("Est", "1", "1"),
        ("Est", "2", "1"),
    ]
    assert {r["PowerEstimate"] for r in rows} == {"0.065"}
    capsys.readouterr()


def test_decoded_export_needs_a_csv_name(tmp_path, log, capsys):
    assert main(["export", str(log), str(tmp_path / "x.blf"), "--decoded"]) == 2
    assert "--decoded writes CSV" in capsys.readouterr().err


def test_compact_mcap_export(tmp_path, log, capsys):
    out = tmp_path / "c.mcap"
    assert main(["export", str(log), str(out), "--compact"]) == 0
    back = list(can.LogReader(str(out)))
    assert [bytes(m.data) for m in back] == [bytes(m.data) for m in two_ticks()]
    assert main(["export", str(log), str(tmp_path / "c.asc"), "--compact"]) == 2
    capsys.readouterr()


def test_blf_export_numbers_channels_blf_cannot_name(tmp_path, capsys):
    """A virtual bus name (bess-hil run logs) is no BLF channel number: it gets a free one."""
    src = tmp_path / "named.mcap"
    frames = two_ticks()
    for m in frames[:5]:
        m.channel = "bess-hil-9c117834"
    with McapWriter(src) as w:
        for m in frames:
            w.on_message_received(m)
    out = tmp_path / "named.blf"
    assert main(["export", str(src), str(out)]) == 0
    # can0 (written after it) keeps python-can's number 0 (BLF 1): the name gets the next
    assert "channel 'bess-hil-9c117834' is BLF channel 2" in capsys.readouterr().err
    back = list(can.LogReader(str(out)))
    assert [m.channel for m in back] == [1] * 5 + [0] * (len(frames) - 5)
    assert [bytes(m.data) for m in back] == [bytes(m.data) for m in two_ticks()]
