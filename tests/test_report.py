"""``bess-hil report``: every figure of Cases 1-4, the summary, one-line errors."""

from __future__ import annotations

import re

import pytest

from bus_sim.cli import main
from bus_sim.report import FIGURES
from hil_scenarios import shipped

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
BASE_FIGURES = ("soc", "power", "consensus", "supply_demand")


def _check_png(path) -> None:
    data = path.read_bytes()
    assert len(data) > 10_000, f"{path.name}: {len(data)} bytes"
    assert data[:8] == PNG_SIGNATURE, f"{path.name} is not a PNG"
    # IHDR first, with a sensible size (width, height big-endian at bytes 16..24)
    assert data[12:16] == b"IHDR"
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert 400 <= width <= 3000 and 300 <= height <= 3000, (path.name, width, height)


@pytest.mark.parametrize("case", ["case1", "case2", "case3", "case4"])
def test_report_from_scenario_has_every_figure(case, tmp_path, capsys):
    out = tmp_path / case
    assert main(["report", str(shipped(case)), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert str(out / "index.md") in printed

    expected = [FIGURES[k] for k in BASE_FIGURES]
    if case == "case2":
        expected.append(FIGURES["comparison"])
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == sorted(expected)
    for name in expected:
        _check_png(out / name)

    md = (out / "index.md").read_text()
    html = (out / "index.html").read_text()
    for name in expected:
        assert f"]({name})" in md, name
        assert f'src="{name}"' in html, name
    # metrics table in a code block, scenario name and description
    block = re.search(r"```text\n(.*?)\n```", md, re.S)
    assert block and "a2 spread (min)" in block.group(1) and "verdict" in block.group(1)
    assert f"`{case}`" in md and "Case" in md
    if case == "case2":
        header = block.group(1).splitlines()[0]
        assert "ppc" in header and "prescribed_time" in header and "linear" in header
    else:
        assert "all within paper bounds" in block.group(1)


def test_bad_inputs_are_one_line_and_exit_code_2(tmp_path, capsys):
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text(shipped("case1").read_text().replace("soc0 = 0.8", "soc0 = 1.8"))
    not_a_log = tmp_path / "junk.mcap"
    not_a_log.write_bytes(b"this is not an MCAP file\n" * 10)
    cases = [
        (str(bad_toml), "nodes[0].soc0"),
        (str(tmp_path / "missing.toml"), "missing.toml"),
        (str(tmp_path / "missing.mcap"), "missing.mcap"),
        (str(not_a_log), "junk.mcap"),
    ]
    for source, mention in cases:
        assert main(["report", source, "-o", str(tmp_path / "out")]) == 2, source
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1, err
        assert err.startswith("bess-hil: error: ") and mention in err, err
    assert not list(tmp_path.glob("out/*.png"))
