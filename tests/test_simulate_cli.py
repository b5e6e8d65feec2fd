"""``bess-hil simulate``: metrics table, time series, one-line errors."""

from __future__ import annotations

import numpy as np

from bus_sim.cli import main
from hil_scenarios import shipped


def test_simulate_prints_metrics_and_writes_csv_and_npz(tmp_path, capsys):
    out = tmp_path / "case1.csv"
    assert main(["simulate", str(shipped("case1")), "-o", str(out), "--check"]) == 0
    text = capsys.readouterr().out
    assert "all within paper bounds" in text and "a2 spread (min)" in text
    table = np.genfromtxt(out, delimiter=",", names=True)
    assert table.size == 3601 and table["t_h"][-1] == 10.0
    npz = tmp_path / "case1.npz"
    assert main(["simulate", str(shipped("case1")), "-o", str(npz), "--mode", "continuous"]) == 0
    data = np.load(npz)
    assert data["soc"].shape == (3601, 4)


def test_simulate_writes_one_file_per_compared_estimator(tmp_path, capsys):
    out = tmp_path / "c2.csv"
    assert main(["simulate", str(shipped("case2")), "-o", str(out)]) == 0
    assert {p.name for p in tmp_path.iterdir()} == {
        "c2.csv",
        "c2.prescribed_time.csv",
        "c2.linear.csv",
    }


def test_bad_scenario_is_one_line_and_exit_code_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(shipped("case1").read_text().replace("soc0 = 0.8", "soc0 = 1.8"))
    assert main(["simulate", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith("bess-hil: error: ") and "bad.toml" in err and "nodes[0].soc0" in err


def test_output_into_a_closed_pipe_stops_quietly():
    import subprocess
    import sys

    proc = subprocess.run(
        f"'{sys.executable}' -m bus_sim dbc | head -n 2",
        shell=True,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert len(proc.stdout.splitlines()) == 2
    assert "Traceback" not in proc.stderr
