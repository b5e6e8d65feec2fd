"""The DBC file itself: loads in plain cantools, follows DESIGN section 3, is installed."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import cantools
import pytest

from dbc import dbc_path
from hil_scenarios.model import MIN_RHO_INF

VENV_BIN = Path(sys.executable).parent
EXPECTED = {
    # name: (frame id in the DBC, cycle time ms, sender, NodeIdBase)
    "Sync": (0x080, 100, "BusSim", None),
    "Est": (0x181, 100, "Node", 0x180),
    "Meas": (0x201, 100, "BusSim", 0x200),
    "Cmd": (0x281, 100, "Node", 0x280),
    "Heartbeat": (0x701, 1000, "Node", 0x700),
}


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(dbc_path()), strict=True)


def test_dbc_is_where_the_package_says():
    assert dbc_path().is_file()
    assert dbc_path().name == "bess_hil.dbc"


def test_messages_ids_cycle_times_senders(db):
    assert {m.name for m in db.messages} == set(EXPECTED)
    assert {n.name for n in db.nodes} == {"BusSim", "Node"}
    for name, (frame_id, cycle, sender, base) in EXPECTED.items():
        m = db.get_message_by_name(name)
        assert m.frame_id == frame_id
        assert not m.is_extended_frame and not m.is_fd
        assert m.length == 8
        assert m.cycle_time == cycle
        assert m.dbc.attributes["GenMsgCycleTime"].value == cycle
        assert m.senders == [sender]
        assert m.comment
        attr = m.dbc.attributes.get("NodeIdBase")
        assert (attr.value if attr else None) == base
        if base is not None:
            assert m.frame_id == base + 1  # defined at node 1's id


def test_every_signal_has_a_unit_or_a_value_table(db):
    for m in db.messages:
        for s in m.signals:
            assert s.unit or s.choices, f"{m.name}.{s.name}"
            assert s.byte_order == "little_endian" and not s.is_signed
            assert s.start + s.length <= 64


def test_node_frames_carry_e2e_fields_in_bytes_0_and_1(db):
    for name in ("Est", "Meas", "Cmd", "Heartbeat"):
        m = db.get_message_by_name(name)
        crc, ctr = m.get_signal_by_name("Crc"), m.get_signal_by_name("AliveCounter")
        assert (crc.start, crc.length) == (0, 8)
        assert (ctr.start, ctr.length) == (8, 4)
    assert {s.name for s in db.get_message_by_name("Sync").signals} == {"Tick", "PeriodMs"}


@pytest.mark.parametrize(
    "message, signal",
    [
        ("Est", "PowerEstimate"),
        ("Est", "SocEstimate"),
        ("Meas", "SoC"),
        ("Meas", "Load"),
        ("Cmd", "PowerSetpoint"),
        ("Heartbeat", "MaxXi"),
    ],
)
def test_sna_is_all_ones_and_outside_the_range(db, message, signal):
    s = db.get_message_by_name(message).get_signal_by_name(signal)
    all_ones = (1 << s.length) - 1
    assert s.choices == {all_ones: "SNA"}
    sna_physical = all_ones * s.scale + s.offset
    assert sna_physical > s.maximum
    # the valid range ends exactly one raw step below SNA
    assert round((s.maximum - s.offset) / s.scale) == all_ones - 1


@pytest.mark.parametrize(
    "message, signal",
    [("Est", "PowerEstimate"), ("Est", "SocEstimate"), ("Cmd", "PowerSetpoint")],
)
def test_estimates_and_power_resolve_100_times_finer_than_min_rho_inf(db, message, signal):
    s = db.get_message_by_name(message).get_signal_by_name(signal)
    assert s.scale <= MIN_RHO_INF / 100
    # charging (negative power) and estimator overshoot fit
    assert s.minimum <= -1.0 and s.maximum >= 1.31


def test_value_tables(db):
    mode = db.get_message_by_name("Cmd").get_signal_by_name("Mode")
    assert {k: str(v) for k, v in mode.choices.items()} == {
        0: "Idle",
        1: "Discharge",
        2: "Charge",
        3: "Fault",
    }
    state = db.get_message_by_name("Heartbeat").get_signal_by_name("NodeState")
    assert {k: str(v) for k, v in state.choices.items()} == {
        0: "BootUp",
        4: "Stopped",
        5: "Operational",
        127: "PreOperational",
    }


def _cantools_cli() -> list[str]:
    exe = VENV_BIN / "cantools"
    if exe.exists():
        return [str(exe)]
    return [sys.executable, "-m", "cantools"]


def test_cantools_dump_reads_the_file():
    out = subprocess.run(
        [*_cantools_cli(), "dump", str(dbc_path())],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    for name, (frame_id, _cycle, _sender, _base) in EXPECTED.items():
        assert f"Name:           {name}" in out.stdout
        assert f"Id:             0x{frame_id:x}" in out.stdout
    assert "Cycle time:     1000 ms" in out.stdout


def test_plain_cantools_decodes_node_1_and_reports_sna(db):
    from bms_node.codec import get_codec

    msg = get_codec().encode("Est", 1, {"PowerEstimate": 0.25, "SocEstimate": None}, counter=3)
    plain = db.decode_message(msg.arbitration_id, bytes(msg.data))
    assert plain["PowerEstimate"] == pytest.approx(0.25, abs=1e-9)
    assert plain["SocEstimate"] == "SNA"
    assert plain["AliveCounter"] == 3


@pytest.mark.slow
def test_non_editable_install_finds_the_dbc(tmp_path):
    """``pip install .`` (not editable) into a target dir; run from elsewhere; DBC found."""
    repo = Path(__file__).resolve().parents[1]
    if not (repo / "pyproject.toml").exists():  # pragma: no cover
        pytest.skip("not run from a source tree")
    src = tmp_path / "src"
    shutil.copytree(
        repo,
        src,
        ignore=shutil.ignore_patterns(".git", "*.egg-info", "__pycache__", "build", ".*cache"),
    )
    target = tmp_path / "site"
    base = [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target"]
    # Offline first; an old setuptools without the ``wheel`` package cannot build a wheel
    # in this environment, then let pip fetch its build backend (needs the package index).
    run = subprocess.run(
        [*base, str(target), "--no-build-isolation", str(src)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    if run.returncode != 0 and "bdist_wheel" in run.stdout + run.stderr:
        shutil.rmtree(target, ignore_errors=True)
        run = subprocess.run(
            [*base, str(target), str(src)],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=tmp_path,
        )
        if run.returncode != 0 and any(
            word in run.stdout + run.stderr
            for word in ("NewConnectionError", "No matching distribution", "Network is")
        ):
            pytest.skip("building needs the package index, which is not reachable")
    assert run.returncode == 0, run.stdout + run.stderr
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = dict(os.environ, PYTHONPATH=str(target))
    code = (
        "import dbc, bms_node.codec as c; p = dbc.dbc_path(); "
        "assert p.is_file(), p; print(p); print(len(c.Codec(p).messages))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=env,
        cwd=elsewhere,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    path_line, count_line = out.stdout.split()
    assert Path(path_line).is_relative_to(target)
    assert count_line == "5"
