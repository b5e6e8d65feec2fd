"""What other CAN tools see: a 12-node run exported to candump format decodes with cantools
(its CLI, as a user types it, and its API) without one unknown frame id; canmatrix loads the
DBC, sees every message and decodes the same values."""

from __future__ import annotations

import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

import cantools
import pytest

from dbc import dbc_path
from dbc.codec import KINDS, get_codec
from dbc.layout import SENSOR_KINDS
from hil_scenarios import shipped

VENV_BIN = Path(sys.executable).parent
#: candump -L line, as `bess-hil export LOG out.log` writes it: (time) channel id#data [R|T]
CANDUMP = re.compile(r"^\((?P<t>[\d.]+)\) (?P<ch>\S+) (?P<id>[0-9A-F]{3})#(?P<data>[0-9A-F]*)")


def _cli(tool: str) -> list[str]:
    exe = VENV_BIN / tool
    return [str(exe)] if exe.exists() else [sys.executable, "-m", tool]


@pytest.fixture(scope="module")
def case4_candump(tmp_path_factory) -> Path:
    """Case 4 (12 nodes) for 0.5 h simulated through `bess-hil run`, exported to candump."""
    tmp = tmp_path_factory.mktemp("case4")
    text = Path(shipped("case4")).read_text()
    assert "duration_h = 10.0" in text
    scenario = tmp / "case4_short.toml"
    scenario.write_text(text.replace("duration_h = 10.0", "duration_h = 0.5"))
    log, out = tmp / "case4.mcap", tmp / "case4.log"
    for args in (["run", str(scenario), "-o", str(log), "-q"], ["export", str(log), str(out)]):
        proc = subprocess.run(
            [sys.executable, "-m", "bus_sim", *args], capture_output=True, text=True, timeout=300
        )
        assert proc.returncode == 0, proc.stderr
    return out


def test_cantools_decode_cli_knows_every_frame_of_12_nodes(case4_candump):
    lines = case4_candump.read_text().splitlines()
    with case4_candump.open() as f:
        proc = subprocess.run(
            [*_cli("cantools"), "decode", "--single-line", str(dbc_path())],
            stdin=f,
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout.splitlines()
    assert len(out) == len(lines) > 7000
    assert not [line for line in out if "Unknown frame id" in line]
    # every line names its node's own message: Est_1 .. Est_12, Heartbeat_1 .. _12, ...
    names = Counter(m.group(1) for line in out if (m := re.search(r" :: (\w+)\(", line)))
    assert sum(names.values()) == len(lines)
    for kind in ("Est", "Meas", "Cmd", "Diag", "Heartbeat"):
        assert {f"{kind}_{n}" for n in range(1, 13)} <= set(names), kind
    assert names["Heartbeat_12"] == names["Diag_12"] == names["Sync"] // 10 + 1
    assert "NodeState: Operational" in next(line for line in out if "Heartbeat_7(" in line)


def test_cantools_api_decodes_every_candump_line_like_the_codec(case4_candump):
    db = cantools.database.load_file(str(dbc_path()))
    codec = get_codec()
    kinds = Counter()
    for line in case4_candump.read_text().splitlines():
        m = CANDUMP.match(line)
        assert m, line
        fid, data = int(m["id"], 16), bytes.fromhex(m["data"])
        plain = db.decode_message(fid, data, decode_choices=False)  # KeyError if unknown
        ours = codec.decode_data(fid, data)
        kinds[ours.kind] += 1
        for name, value in ours.signals.items():
            if value is None:
                assert str(db.decode_message(fid, data)[name]) == "SNA", (line, name)
            else:
                assert plain[name] == pytest.approx(value, abs=1e-12), (line, name)
    assert set(kinds) == set(KINDS) - set(SENSOR_KINDS)  # (a run without sensors)


def test_canmatrix_loads_the_dbc_and_sees_every_message(case4_candump):
    import canmatrix.formats

    matrix = canmatrix.formats.loadp_flat(str(dbc_path()))
    codec = get_codec()
    names = {f.name for f in matrix.frames}
    expected = {"Sync"} | {f"{k}_{n}" for k in KINDS if k != "Sync" for n in range(1, 128)}
    # the CiA 301 NMT command and the end of run, not codec kinds
    assert names == expected | {"Nmt", "RunEnd"}
    nmt = matrix.frame_by_id(canmatrix.ArbitrationId(0x000))
    assert nmt.name == "Nmt" and nmt.size == 2
    for frame in matrix.frames:
        if frame.name in ("Nmt", "RunEnd"):
            continue
        kind, node = codec.parse_id(frame.arbitration_id.id)
        assert frame.name == (kind if node is None else f"{kind}_{node}")
        assert frame.size == codec.messages[kind].length
        if node is not None:
            assert int(frame.attributes["NodeId"]) == node
            assert int(frame.attributes["FunctionCode"]) == codec.messages[kind].function_code
    # and decodes the exported frames to the codec's values (first 2000 lines)
    for line in case4_candump.read_text().splitlines()[:2000]:
        m = CANDUMP.match(line)
        fid, data = int(m["id"], 16), bytes.fromhex(m["data"])
        ours = codec.decode_data(fid, data)
        frame = matrix.frame_by_id(canmatrix.ArbitrationId(fid))
        decoded = frame.decode(data)
        for name, value in ours.signals.items():
            if value is not None:
                assert float(decoded[name].phys_value) == pytest.approx(value, abs=1e-9)
