"""``bess-hil report``: every figure of Cases 1-4, the summary, one-line errors."""

from __future__ import annotations

import re

import pytest

from bus_sim.cli import main
from bus_sim.report.figures import FIGURES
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


# case2: the comparison figure beside the base ones; case4: 12 nodes (case1 and case3 draw the
# same figures as case4, by the same code, from 4 nodes)
@pytest.mark.parametrize("case", ["case2", "case4"])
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


@pytest.fixture(scope="module")
def short_case2_log(tmp_path_factory):
    """A 2 h Case 2 run on the virtual bus, logged to MCAP by ``bess-hil run``."""
    base = tmp_path_factory.mktemp("log")
    scenario = base / "case2_short.toml"
    scenario.write_text(
        shipped("case2").read_text().replace("duration_h = 10.0", "duration_h = 2.0")
    )
    log = base / "case2_short.mcap"
    assert main(["run", str(scenario), "-o", str(log), "-q"]) == 0
    return log


def test_report_from_mcap_log_labels_the_comparators_reference(short_case2_log, tmp_path, capsys):
    capsys.readouterr()
    out = tmp_path / "rep"
    assert main(["report", str(short_case2_log), "-o", str(out)]) == 0
    captured = capsys.readouterr()
    assert str(out / "index.md") in captured.out and captured.err == ""
    for key in (*BASE_FIGURES, "comparison"):
        _check_png(out / FIGURES[key])
    md = (out / "index.md").read_text()
    header = re.search(r"```text\n(.*?)\n", md).group(1)
    assert "ppc (bus)" in header
    assert "prescribed_time (reference)" in header and "linear (reference)" in header
    assert "truncated" not in md


def test_report_from_truncated_log_warns_once_and_notes_it(short_case2_log, tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    data = short_case2_log.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    capsys.readouterr()
    out = tmp_path / "rep"
    assert main(["report", str(cut), "-o", str(out)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("bess-hil: warning: ") and "truncated" in err[0]
    t_end = float(re.search(r"up to t = ([0-9.]+) h", err[0]).group(1))
    assert 0.1 < t_end < 2.0
    md = (out / "index.md").read_text()
    assert f"up to t = {err[0].split('up to t = ')[1]}" in md
    for key in (*BASE_FIGURES, "comparison"):
        _check_png(out / FIGURES[key])
    # the comparators are cut to the bus run's span: every run ends at the same tick
    ends = re.findall(r"t = 0 \.\. ([0-9.]+) h", md)
    assert len(ends) == 3 and len(set(ends)) == 1


def test_funnel_escapes_and_a_lost_node_are_drawn(tmp_path):
    """A step load breaks the funnel (Assumption 1): the report counts the escapes."""
    from bus_sim.reference.runner import simulate
    from bus_sim.report.figures import write_report
    from hil_scenarios.loader import loads_scenario

    text = shipped("case3").read_text().replace("duration_h = 10.0", "duration_h = 6.0")
    text = text.replace(
        'load = { kind = "sine", offset = 0.06, amplitude = 0.01, omega = 1.0, phase = 0.0 }',
        'load = { kind = "steps", times = [0.0, 1.0], values = [0.06, 0.17] }',
    )
    scenario = loads_scenario(text, source="step.toml")
    trace = simulate(scenario, "fixed")
    assert trace.violations and not trace.alive[-1].all()
    index = write_report(scenario, {"ppc": trace}, tmp_path, notes=["step load at 1 h"])
    md = index.read_text()
    assert "step load at 1 h" in md and f"{len(trace.violations)} funnel escape(s)" in md
    assert "NO (" in md  # the metrics table says the funnel did not hold
    for key in BASE_FIGURES:
        _check_png(tmp_path / FIGURES[key])
