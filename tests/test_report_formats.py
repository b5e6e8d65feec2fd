"""``bess-hil report --format``: PNG, SVG and PDF figures, mathtext labels; missing packages."""

from __future__ import annotations

import sys

import pytest

from bus_sim.cli import main
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario

MAGIC = {"png": b"\x89PNG\r\n\x1a\n", "pdf": b"%PDF-"}
FIGURE_STEMS = ("soc", "power", "consensus", "supply_demand")


def case1_cut(tmp_path, hours: float = 1.0):
    text = shipped("case1").read_text(encoding="utf-8")
    path = tmp_path / "case1_cut.toml"
    path.write_text(text.replace("duration_h = 10.0", f"duration_h = {hours}"), encoding="utf-8")
    return path


def _one_line(capsys) -> str:
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    return lines[0]


def test_report_writes_png_svg_and_pdf(tmp_path, capsys):
    out = tmp_path / "rep"
    rc = main(["report", str(case1_cut(tmp_path)), "-o", str(out), "--format", "png,svg,pdf"])
    assert rc == 0
    capsys.readouterr()
    for stem in FIGURE_STEMS:
        for fmt in ("png", "svg", "pdf"):
            data = (out / f"{stem}.{fmt}").read_bytes()
            assert len(data) > 10_000, (stem, fmt, len(data))
            if fmt == "svg":
                assert data.startswith(b"<?xml") and b"<svg" in data[:2000]
                assert data.rstrip().endswith(b"</svg>")
            else:
                assert data.startswith(MAGIC[fmt]), (stem, fmt)
        assert (out / f"{stem}.pdf").read_bytes().rstrip().endswith(b"%%EOF")
    md = (out / "index.md").read_text()
    assert "![" in md and "(soc.png)" in md and "[soc.svg](soc.svg)" in md and "soc.pdf" in md


def test_pdf_only_report_links_the_files(tmp_path, capsys):
    out = tmp_path / "rep"
    assert main(["report", str(case1_cut(tmp_path, 0.3)), "-o", str(out), "--format", "pdf"]) == 0
    capsys.readouterr()
    assert sorted(p.suffix for p in out.iterdir()) == [".html", ".md"] + [".pdf"] * 4
    assert "[soc.pdf](soc.pdf)" in (out / "index.md").read_text()


@pytest.mark.parametrize("bad", ["gif", "png,jpeg", ","])
def test_bad_format_is_one_line(tmp_path, capsys, bad):
    rc = main(["report", str(case1_cut(tmp_path)), "-o", str(tmp_path / "r"), "--format", bad])
    assert rc == 2
    assert "--format" in _one_line(capsys)
    assert not (tmp_path / "r").exists()


def test_labels_are_mathtext_and_titles_name_the_run_in_words(tmp_path):
    from bus_sim.reference.runner import simulate
    from bus_sim.report.figures import figure_consensus, figure_power, figure_soc

    scenario = load_scenario(case1_cut(tmp_path, 0.3))
    trace = simulate(scenario, "fixed")
    power = figure_power(scenario, "ppc", trace).axes[0]
    assert r"$\hat P_i$" in power.get_ylabel() and "(1/h)" in power.get_ylabel()
    soc = figure_soc(scenario, "ppc", trace).axes[0]
    assert r"$\hat E_i$" in soc.get_title()
    consensus = figure_consensus(scenario, "ppc", trace)
    ylabels = [ax.get_ylabel() for ax in consensus.axes]
    assert r"$|\xi_{ij}|$ (1)" in ylabels and r"$\hat P_i - \hat P_j$ (1/h)" in ylabels
    titles = [power.get_title(), soc.get_title(), consensus.get_suptitle()]
    for title in titles:
        assert title.startswith("Case 1 (effectiveness): ")
        assert "prescribed-performance estimator, reference, sample-and-hold" in title
        for internal in ("case1", "ppc", "(fixed)", "Phat", "Ehat"):
            assert internal not in title, (internal, title)


def test_report_without_matplotlib_says_what_to_install(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    rc = main(["report", str(case1_cut(tmp_path)), "-o", str(tmp_path / "r")])
    assert rc == 2
    line = _one_line(capsys)
    assert line.startswith("bess-hil: error: ") and "pip install matplotlib" in line


def test_mf4_without_asammdf_says_what_to_install(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "asammdf", None)
    scenario = case1_cut(tmp_path, 0.02)
    log = tmp_path / "r.mcap"
    assert main(["run", str(scenario), "-o", str(log), "-q"]) == 0
    capsys.readouterr()
    assert main(["export", str(log), str(tmp_path / "out.mf4")]) == 2
    line = _one_line(capsys)
    assert "out.mf4" in line and "pip install asammdf" in line
    (tmp_path / "in.mf4").write_bytes(b"MDF     4.10    ")
    assert main(["replay", str(tmp_path / "in.mf4"), "-c", "report-formats-mf4"]) == 2
    line = _one_line(capsys)
    assert "in.mf4" in line and "to read .mf4" in line and "pip install asammdf" in line
