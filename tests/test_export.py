"""bess-hil export: raw frames through python-can's writers, read back."""

from __future__ import annotations

import can
import pytest

from bus_sim.cli import main
from bus_sim.mcaplog import McapReader, McapWriter


def frames() -> list[can.Message]:
    out = []
    for i in range(250):
        out.append(
            can.Message(
                timestamp=1_700_000_000.0 + i * 0.004,
                arbitration_id=(0x180, 0x200, 0x280)[i % 3] + i % 7 + 1,
                is_extended_id=False,
                data=bytes([i % 256, (i * 7) % 256, 0, 1, 2, 3, 4, i % 3]),
                channel="can0",
            )
        )
    out.append(can.Message(timestamp=1_700_000_001.5, arbitration_id=0x1ABCDE,
                           is_extended_id=True, data=b"\x01\x02", channel="can0"))  # fmt: skip
    return out


@pytest.fixture
def log(tmp_path):
    path = tmp_path / "run.mcap"
    with McapWriter(path) as writer:
        for msg in frames():
            writer.on_message_received(msg)
    return path


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".log", ".csv", ".trc", ".mcap"])
def test_export_reads_back_the_same_frames(tmp_path, log, suffix, capsys):
    out = tmp_path / f"out{suffix}"
    assert main(["export", str(log), str(out)]) == 0
    assert f"{len(frames())} frames written" in capsys.readouterr().err
    back = list(can.LogReader(out))
    assert len(back) == len(frames())
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in back] == [
        (m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in frames()
    ]
    # relative times (ASC and TRC readers count from the start of the file)
    sent = frames()
    assert [m.timestamp - back[0].timestamp for m in back] == pytest.approx(
        [m.timestamp - sent[0].timestamp for m in sent], abs=1e-3
    )


def test_export_from_blf_to_mcap_and_selection(tmp_path, log):
    assert main(["export", str(log), str(tmp_path / "a.blf")]) == 0
    assert main(["export", str(tmp_path / "a.blf"), str(tmp_path / "b.mcap"),
                 "--id-filter", "0x180:0x780", "--stop", "0.5"]) == 0  # fmt: skip
    back = list(McapReader(tmp_path / "b.mcap"))
    expected = [
        m for m in frames()
        if m.arbitration_id & 0x780 == 0x180 and m.timestamp - frames()[0].timestamp <= 0.5
    ]  # fmt: skip
    assert [bytes(m.data) for m in back] == [bytes(m.data) for m in expected]


@pytest.mark.parametrize("out, message", [("out.xyz", "no writer for .xyz"), ("out", "no writer")])
def test_unknown_output_format_is_a_one_line_error(tmp_path, log, capsys, out, message):
    assert main(["export", str(log), str(tmp_path / out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err


def test_missing_or_bad_input_is_a_one_line_error(tmp_path, capsys):
    assert main(["export", str(tmp_path / "none.mcap"), str(tmp_path / "o.blf")]) == 2
    assert "no such file" in capsys.readouterr().err
    (tmp_path / "bad.mcap").write_text("not mcap")
    assert main(["export", str(tmp_path / "bad.mcap"), str(tmp_path / "o.blf")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not an MCAP file" in err
    assert not (tmp_path / "o.blf").exists()  # nothing written for a bad input


def test_truncated_input_exports_what_is_there(tmp_path, log, capsys):
    data = log.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[:-50])  # footer gone, all chunks intact
    assert main(["export", str(tmp_path / "cut.mcap"), str(tmp_path / "o.asc")]) == 0
    assert "truncated" in capsys.readouterr().err
    assert len(list(can.LogReader(tmp_path / "o.asc"))) == len(frames())
