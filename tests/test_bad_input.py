"""Bad input at the edges (issue 7): one line naming the problem on stderr, non-zero exit,
no traceback -- an unknown interface, logs that are garbage / truncated / not MCAP, bad
option values."""

from __future__ import annotations

import os

import numpy as np
import pytest

from bus_sim.cli import main
from hil_scenarios import shipped

MCAP_MAGIC = b"\x89MCAP0\r\n"


def _one_error_line(capsys, *needles: str, warnings: bool = False) -> str:
    """The one error line on stderr (``warnings``: besides any warning lines), with ``needles``."""
    err = capsys.readouterr().err
    lines = [line for line in err.strip().splitlines() if not (warnings and "warning:" in line)]
    assert "Traceback" not in err
    assert len(lines) == 1, err
    assert "error: " in lines[0]
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def test_unknown_interface(tmp_path, capsys):
    rc = main(["run", str(shipped("case1")), "-i", "nosuchbus", "-o", str(tmp_path / "x.mcap")])
    assert rc == 2
    _one_error_line(capsys, "nosuchbus", "Unknown interface")


@pytest.fixture()
def bad_logs(tmp_path):
    rng = np.random.default_rng(3)
    noise = rng.integers(0, 256, 5000, dtype="uint8").tobytes()
    logs = {
        "garbage": noise,  # random bytes: no MCAP magic
        "text": b"timestamp,id,data\n1.0,0x181,00\n",  # not MCAP at all
        "truncated_garbage": MCAP_MAGIC + noise,  # MCAP magic, then garbage
        "empty": b"",
    }
    paths = {}
    for name, data in logs.items():
        paths[name] = tmp_path / f"{name}.mcap"
        paths[name].write_bytes(data)
    return paths


@pytest.mark.parametrize("name", ["garbage", "text", "truncated_garbage", "empty"])
@pytest.mark.parametrize("command", ["report", "replay", "export"])
def test_bad_log_file(bad_logs, tmp_path, capsys, command, name):
    log = str(bad_logs[name])
    argv = {
        "report": ["report", log, "-o", str(tmp_path / "rep")],
        "replay": ["replay", log, "--max"],
        "export": ["export", log, str(tmp_path / "out.blf")],
    }[command]
    assert main(argv) == 2
    line = _one_error_line(capsys, os.path.basename(log))
    expected = "truncated" if name == "truncated_garbage" else ""
    assert expected in line
    if command == "export":
        assert not (tmp_path / "out.blf").exists()  # no empty output left behind


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["run", "SCEN", "--timeout", "abc"], "invalid float value: 'abc'"),
        (["run", "SCEN", "--estimator", "kalman"], "invalid choice: 'kalman'"),
        (["run", "SCEN", "--timeout", "-1"], "--timeout: -1 is outside"),
        (["replay", "LOG", "--speed", "-3"], "--speed"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
    ],
)
def test_bad_option_value(tmp_path, capsys, argv, needle):
    log = tmp_path / "none.mcap"
    argv = [str(shipped("case1")) if a == "SCEN" else str(log) if a == "LOG" else a for a in argv]
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's own errors exit
        rc = exc.code
    assert rc == 2
    _one_error_line(capsys, needle)
