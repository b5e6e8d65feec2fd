"""Bad input (issue 7): a DBC that does not match the code. The codec refuses it with a
DbcError naming the file and the problem; ``bess-hil`` pointed at it through ``BESS_HIL_DBC``
prints that one line and exits 2, without a traceback."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from dbc import DBC_PATH
from dbc.codec import Codec
from dbc.errors import DbcError

MISMATCHES = {
    "renamed_signal": (
        "PowerEstimate",
        "PowerEstimat",
        "message Est_1: signals ['AliveCounter', 'Crc', 'PowerEstimat', 'SocEstimate'] differ",
    ),
    # node 1's renamed in its SG_ line only: cantools' strict load fails with a message of two
    # lines
    "dangling_value_table": (
        "SG_ PowerEstimate :",
        "SG_ PowerEstimat :",
        'not a loadable DBC file: DBC: "unused VAL_ entries in DBC: VAL_ 385 PowerEstimate"',
    ),
    "short_frame": (
        "BO_ 385 Est_1: 8",
        "BO_ 385 Est_1: 7",
        "message Est_1: must be a classic CAN frame of 8 data bytes",
    ),
    # the CiA 301 heartbeat is one byte: an 8-byte one (the old layout) is refused
    "long_heartbeat": (
        "BO_ 1795 Heartbeat_3: 1 Node",
        "BO_ 1795 Heartbeat_3: 8 Node",
        "message Heartbeat_3: must be a classic CAN frame of 1 data bytes",
    ),
    "not_a_dbc": (None, "this is not a DBC file\n", "not a loadable DBC file"),
}


ONE_COPY = {"dangling_value_table"}


def _bad_dbc(tmp_path: Path, case: str) -> tuple[Path, str]:
    old, new, words = MISMATCHES[case]
    text = DBC_PATH.read_text()
    if old is None:
        text = new
    else:
        assert old in text
        # node 1's copy only where the case is about one message (the others stay valid)
        text = text.replace(old, new, 1 if case in ONE_COPY else -1)
    path = tmp_path / f"{case}.dbc"
    path.write_text(text)
    return path, words


def _bess_hil(args, dbc):
    env = dict(os.environ, BESS_HIL_DBC=str(dbc))
    return subprocess.run(
        [sys.executable, "-m", "bus_sim", *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.parametrize("case", list(MISMATCHES))
def test_codec_refuses_a_mismatched_dbc(tmp_path, case):
    path, words = _bad_dbc(tmp_path, case)
    with pytest.raises(DbcError) as info:
        Codec(path)
    msg = str(info.value)
    assert msg.startswith(str(path)) and words in msg and "\n" not in msg


@pytest.mark.parametrize("case", ["renamed_signal", "dangling_value_table", "short_frame"])
def test_bess_hil_dbc_with_a_mismatched_dbc_gives_one_line(tmp_path, case):
    path, words = _bad_dbc(tmp_path, case)
    proc = _bess_hil(["dbc"], path)
    assert proc.returncode == 2, proc
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert str(path) in lines[0] and words in lines[0]
    assert proc.stdout == ""


def test_bess_hil_dbc_with_a_missing_dbc(tmp_path):
    proc = _bess_hil(["dbc"], tmp_path / "nosuch.dbc")
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "nosuch.dbc: DBC file not found" in lines[0], proc.stderr


def test_bess_hil_dbc_with_a_matching_copy(tmp_path):
    copy = tmp_path / "copy.dbc"
    copy.write_text(DBC_PATH.read_text())
    proc = _bess_hil(["dbc"], copy)
    assert proc.returncode == 0, proc.stderr
    assert f"DBC {copy}" in proc.stdout
