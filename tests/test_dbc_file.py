"""The DBC file itself: generated from dbc/layout.py, every message of every node-ID 1..127,
the CiA 301 NMT command and the simulator's end of run, loads in plain cantools, is installed."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import can
import cantools
import pytest

from dbc import DBC_PATH, dbc_path
from dbc.generate import render
from dbc.layout import (
    DBC_MESSAGES,
    MESSAGES,
    NMT_COMMANDS,
    RUN_END_ID,
    RUN_END_REASONS,
    check_layout,
)
from dbc.nmt import NmtCommand, nmt_frame
from hil_scenarios.model import MIN_RHO_INF

VENV_BIN = Path(sys.executable).parent
EXPECTED = {
    # kind: (function code, DLC, cycle time ms, sender); Sync has no node-ID
    "Sync": (0x080, 8, 100, "BusSim"),
    "Est": (0x180, 8, 100, "Node"),
    "Meas": (0x200, 8, 100, "BusSim"),
    "Cmd": (0x280, 8, 100, "Node"),
    "Diag": (0x380, 8, 1000, "Node"),
    "Heartbeat": (0x700, 1, 1000, "Node"),
}
NODES = range(1, 128)


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(dbc_path()), strict=True)


def _names(kind: str) -> list[str]:
    return ["Sync"] if kind == "Sync" else [f"{kind}_{n}" for n in NODES]


def test_dbc_is_where_the_package_says():
    assert dbc_path().is_file()
    assert dbc_path().name == "bess_hil.dbc"


def test_shipped_dbc_is_the_generated_one():
    """One source of truth: the file is exactly what dbc/layout.py generates."""
    assert DBC_PATH.read_text(encoding="utf-8") == render()
    out = subprocess.run(
        [sys.executable, "-m", "dbc.generate", "--check"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr


def test_bess_hil_dbc_write_gives_the_shipped_file(tmp_path):
    path = tmp_path / "out.dbc"
    out = subprocess.run(
        [sys.executable, "-m", "bus_sim", "dbc", "--write", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert path.read_bytes() == DBC_PATH.read_bytes()
    assert out.stdout.strip() == str(path)
    bad = subprocess.run(
        [sys.executable, "-m", "bus_sim", "dbc", "--write", str(tmp_path / "no" / "dir.dbc")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert bad.stderr.count("\n") == 1 and "dir.dbc: cannot write the DBC" in bad.stderr


def test_layout_fits_and_ids_are_unique():
    check_layout()  # raises on overlap, overflow or an id used twice
    # every id the bus can carry is in the DBC exactly once
    ids = [m.frame_id(n) for m in MESSAGES for n in (NODES if m.per_node else [None])]
    assert len(ids) == len(set(ids)) == 1 + 7 * 127  # (Sense and Soc: the sensor frames)
    # the DBC also has the NMT command (id 0x000) and the end of run (0x6A0), which are not
    # codec kinds
    every = [m.frame_id(n) for m in DBC_MESSAGES for n in (NODES if m.per_node else [None])]
    assert sorted(every) == sorted([0x000, RUN_END_ID, *ids])


def test_every_message_of_every_node_with_its_attributes(db):
    assert len(db.messages) == 1 + 1 + 1 + 7 * 127  # Nmt, Sync, RunEnd, 7 kinds x 127 node-IDs
    assert {n.name for n in db.nodes} == {"BusSim", "Node"}
    for kind, (code, dlc, cycle, sender) in EXPECTED.items():
        for name in _names(kind):
            m = db.get_message_by_name(name)
            node = 0 if kind == "Sync" else int(name.rsplit("_", 1)[1])
            attrs = m.dbc.attributes
            assert attrs["FunctionCode"].value == code
            if node:
                assert attrs["NodeId"].value == node
            else:
                assert "NodeId" not in attrs  # the default, 0
            assert m.frame_id == code + node  # COB-ID = function code + node-ID
            assert not m.is_extended_frame and not m.is_fd
            assert m.length == dlc
            assert m.cycle_time == cycle
            assert m.senders == [sender]
            assert m.comment
        if kind != "Sync":
            assert db.get_message_by_frame_id(code + 127).dbc.attributes["NodeId"].value == 127


def test_every_node_has_node_1s_signals(db):
    """Same layout in every copy: a tool decoding node 5 sees what node 1 would send."""
    for kind in EXPECTED:
        if kind == "Sync":
            continue
        shape = None
        for name in _names(kind):
            sigs = [
                (s.name, s.start, s.length, s.scale, s.offset, s.minimum, s.maximum, s.unit)
                for s in db.get_message_by_name(name).signals
            ]
            shape = shape or sigs
            assert sigs == shape, name


def test_every_signal_has_a_unit_or_a_value_table(db):
    for m in db.messages:
        for s in m.signals:
            assert s.unit or s.choices, f"{m.name}.{s.name}"
            assert s.byte_order == "little_endian" and not s.is_signed
            assert s.start + s.length <= 8 * m.length


def test_node_frames_carry_e2e_fields_in_bytes_0_and_1(db):
    for kind in ("Est", "Meas", "Cmd", "Diag"):
        m = db.get_message_by_name(f"{kind}_9")
        crc, ctr = m.get_signal_by_name("Crc"), m.get_signal_by_name("AliveCounter")
        assert (crc.start, crc.length) == (0, 8)
        assert (ctr.start, ctr.length) == (8, 4)
    assert {s.name for s in db.get_message_by_name("Sync").signals} == {"Tick", "PeriodMs"}
    # the CiA 301 heartbeat: one byte, the NMT state, nothing else
    hb = db.get_message_by_name("Heartbeat_9")
    assert [(s.name, s.start, s.length) for s in hb.signals] == [("NodeState", 0, 8)]


@pytest.mark.parametrize(
    "message, signal",
    [
        ("Est", "PowerEstimate"),
        ("Est", "SocEstimate"),
        ("Meas", "SoC"),
        ("Meas", "Load"),
        ("Cmd", "PowerSetpoint"),
        ("Diag", "MaxXiPower"),
        ("Diag", "MaxXiSoc"),
    ],
)
def test_sna_is_all_ones_and_outside_the_range(db, message, signal):
    s = db.get_message_by_name(f"{message}_64").get_signal_by_name(signal)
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
    s = db.get_message_by_name(f"{message}_1").get_signal_by_name(signal)
    assert s.scale <= MIN_RHO_INF / 100
    # charging (negative power) and estimator overshoot fit
    assert s.minimum <= -1.0 and s.maximum >= 1.31


def test_nmt_is_the_plain_cia_301_two_byte_frame(db):
    """Nmt at 0x000, DLC 2: byte 0 the command specifier, byte 1 the node-ID (0 = every node);
    DBC tools decode the frames the NMT master sends. The codec still drops id 0x000
    (``unknown_id``): the node reads NMT before its E2E checker (dbc/nmt.py)."""
    from dbc.codec import get_codec
    from dbc.errors import DecodeError

    m = db.get_message_by_frame_id(0x000)
    assert (m.name, m.length, m.senders, m.is_extended_frame, m.is_fd) == (
        "Nmt",
        2,
        ["BusSim"],
        False,
        False,
    )
    assert [(s.name, s.start, s.length) for s in m.signals] == [
        ("Command", 0, 8),
        ("NodeId", 8, 8),
    ]
    assert m.dbc.attributes["FunctionCode"].value == 0 and "NodeId" not in m.dbc.attributes
    assert NMT_COMMANDS == {int(c): c.name.title().replace("_", "") for c in NmtCommand}
    for cmd in NmtCommand:
        for node in (0, 3, 127):
            frame = nmt_frame(cmd, node)
            plain = db.decode_message(frame.arbitration_id, bytes(frame.data))
            assert str(plain["Command"]) == NMT_COMMANDS[int(cmd)]
            assert (str(plain["NodeId"]) == "AllNodes") if node == 0 else plain["NodeId"] == node
    codec = get_codec()
    assert codec.parse_id(0x000) is None and "Nmt" not in codec.messages
    with pytest.raises(DecodeError) as err:
        codec.decode(nmt_frame(NmtCommand.START, 0))
    assert err.value.kind == "unknown_id"


def test_units(db):
    """Powers in 1/h, SoC and its estimate as fractions (unit "1"), times in tick and ms."""
    units = {
        (m.name.split("_")[0], s.name): s.unit or ""
        for m in db.messages
        if m.name in ("Sync", "Nmt") or m.name.endswith("_1")
        for s in m.signals
    }
    assert units[("Est", "PowerEstimate")] == units[("Meas", "Load")] == "1/h"
    assert units[("Cmd", "PowerSetpoint")] == "1/h"
    assert units[("Est", "SocEstimate")] == units[("Meas", "SoC")] == "1"
    assert units[("Sync", "Tick")] == "tick" and units[("Sync", "PeriodMs")] == "ms"
    assert not any(
        "1/h" in u for (kind, name), u in units.items() if "Soc" in name or "SoC" in name
    )


def test_value_tables(db):
    mode = db.get_message_by_name("Cmd_1").get_signal_by_name("Mode")
    assert {k: str(v) for k, v in mode.choices.items()} == {
        0: "Idle",
        1: "Discharge",
        2: "Charge",
        3: "Fault",
    }
    state = db.get_message_by_name("Heartbeat_127").get_signal_by_name("NodeState")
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
    for kind, (code, _dlc, _cycle, _sender) in EXPECTED.items():
        for node in (0,) if kind == "Sync" else (1, 2, 127):
            name = kind if kind == "Sync" else f"{kind}_{node}"
            assert f"Name:           {name}\n" in out.stdout
            assert f"Id:             0x{code + node:x}\n" in out.stdout
    assert "Cycle time:     1000 ms" in out.stdout


@pytest.mark.parametrize("node", [1, 2, 77, 127])
def test_plain_cantools_decodes_every_node_and_reports_sna(db, node):
    from dbc.codec import get_codec

    codec = get_codec()
    msg = codec.encode("Est", node, {"PowerEstimate": 0.25, "SocEstimate": None}, counter=3)
    plain = db.decode_message(msg.arbitration_id, bytes(msg.data))
    assert db.get_message_by_frame_id(msg.arbitration_id).name == f"Est_{node}"
    assert plain["PowerEstimate"] == pytest.approx(0.25, abs=1e-9)
    assert plain["SocEstimate"] == "SNA"
    assert plain["AliveCounter"] == 3
    beat = codec.encode("Heartbeat", node, {"NodeState": 5})
    assert str(db.decode_message(beat.arbitration_id, bytes(beat.data))["NodeState"]) == (
        "Operational"
    )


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
        ignore=shutil.ignore_patterns(
            ".git", ".venv", "node_modules", "*.egg-info", "__pycache__", "build", ".*cache"
        ),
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
    # every package of the source tree is installed (a sub-package left out of pyproject.toml
    # works in an editable install and fails in this one)
    packages = sorted(
        ".".join(init.parent.relative_to(repo).parts)
        for top in ("bms_node", "bus_sim", "dbc", "hil_scenarios")
        for init in (repo / top).rglob("__init__.py")
    )
    assert "bus_sim.runners" in packages and "bus_sim.core" in packages
    code = (
        "import importlib, dbc, dbc.codec as c; p = dbc.dbc_path(); "
        f"t = {str(target)!r}; "
        f"bad = [m for m in {packages!r} if not importlib.import_module(m).__file__.startswith(t)]; "
        "assert not bad, f'not installed: {bad}'; "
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
    assert count_line == "8"


def test_run_end_is_the_simulators_plain_frame_no_codec_kind(db):
    """RunEnd at 0x6A0, DLC 8: Tick (the run's last tick) and Reason; DBC tools decode it, the
    codec drops it (``unknown_id``: the node reads it before its E2E checker)."""
    from dbc.codec import get_codec
    from dbc.errors import DecodeError

    m = db.get_message_by_frame_id(RUN_END_ID)
    assert (m.name, m.length, m.senders, m.is_extended_frame, m.is_fd) == (
        "RunEnd",
        8,
        ["BusSim"],
        False,
        False,
    )
    assert [(s.name, s.start, s.length) for s in m.signals] == [("Tick", 0, 32), ("Reason", 32, 8)]
    reason = m.get_signal_by_name("Reason")
    assert {k: str(v) for k, v in reason.choices.items()} == RUN_END_REASONS
    plain = db.decode_message(RUN_END_ID, (720).to_bytes(4, "little") + bytes([1, 0, 0, 0]))
    assert plain["Tick"] == 720 and str(plain["Reason"]) == "Interrupted"
    codec = get_codec()
    assert codec.parse_id(RUN_END_ID) is None and "RunEnd" not in codec.messages
    frame = can.Message(arbitration_id=RUN_END_ID, data=bytes(8), is_extended_id=False)
    with pytest.raises(DecodeError) as err:
        codec.decode(frame)
    assert err.value.kind == "unknown_id"
