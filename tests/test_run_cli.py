"""``bess-hil run``: the main job from the command line."""

from __future__ import annotations

import pytest

from bus_sim.cli import main
from bus_sim.logs.log_trace import load_run
from hil_scenarios import shipped


def test_run_writes_log_prints_metrics_load_and_counts(tmp_path, capsys):
    """The main job; a second run writes the same bytes (the whole of Case 1, many chunks:
    chunk boundaries do not depend on how fast the machine wrote them)."""
    log, again = tmp_path / "c1.mcap", tmp_path / "again.mcap"
    assert main(["run", str(shipped("case1")), "-o", str(log), "--check", "-q"]) == 0
    out = capsys.readouterr().out
    assert "metrics from the log" in out and "all within paper bounds" in out
    assert "bus load at 500 kbit/s" in out
    assert "Sync 3601" in out and f"log: {log}" in out
    assert load_run(str(log)).trace.t.size == 3601
    assert main(["run", str(shipped("case1")), "-o", str(again), "-q"]) == 0
    assert log.stat().st_size > 2_000_000  # many chunks
    assert log.read_bytes() == again.read_bytes()


def test_run_refuses_a_non_mcap_output_and_a_bad_timeout(tmp_path, capsys):
    assert main(["run", str(shipped("case1")), "-o", str(tmp_path / "x.csv")]) == 2
    with pytest.raises(SystemExit) as exc:  # an argparse error (bus_sim/cli/argtypes.py)
        main(["run", str(shipped("case1")), "--timeout", "0"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("bess-hil") and "error: " in line for line in err)
    assert "--timeout: 0 is outside (0, 86400]" in err[1]
