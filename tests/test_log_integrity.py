"""Log integrity of ``bess-hil run`` (issue 7): Ctrl-C finishes the MCAP file; SIGKILL leaves
it readable up to its last finished chunk, and ``bess-hil report`` works on it with a warning.

The runs are Case 4 (12 nodes, several seconds of wall time), and the signal comes once the log
holds a finished chunk (150 kB: its metadata and attachments alone are 67 kB), so it lands mid-run;
the log is written as kill.partial.mcap and renamed to its name only when the run ends well.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest
from childproc import default_sigint

from bus_sim.logs.log_trace import load_run
from hil_scenarios import shipped

# wall-clock timing (real time, node processes): run alone, not beside other tests
pytestmark = pytest.mark.wallclock


def _start(log) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "bus_sim", "run", str(shipped("case4")), "-o", str(log), "-q"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=default_sigint,
    )


def _wait_for_chunks(log, proc, min_bytes=150_000, timeout_s=20.0):
    """Until the log holds a finished chunk (the metadata and attachments alone are 67 kB)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        if log.exists() and log.stat().st_size >= min_bytes:
            time.sleep(0.5)
            return
        time.sleep(0.1)
    raise AssertionError("the run wrote no chunk in time")


def test_ctrl_c_finishes_the_log(tmp_path):
    log = tmp_path / "int.mcap"
    proc = _start(log)
    try:
        _wait_for_chunks(tmp_path / "int.partial.mcap", proc)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert "[interrupted]" in out
    logged = load_run(str(log))
    assert not logged.truncated
    n_ticks = logged.scenario.timing.n_ticks + 1
    assert 0 < logged.trace.t.size < n_ticks


def test_sigkill_leaves_a_readable_log_and_report_warns(tmp_path):
    target = tmp_path / "kill.mcap"
    log = tmp_path / "kill.partial.mcap"  # renamed to the target only when the run ends well
    proc = _start(target)
    try:
        _wait_for_chunks(log, proc)
        proc.kill()
        proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert not target.exists()
    logged = load_run(str(log))
    assert logged.truncated
    assert 0 < logged.trace.t.size < logged.scenario.timing.n_ticks + 1
    report = subprocess.run(
        [sys.executable, "-m", "bus_sim", "report", str(log), "-o", str(tmp_path / "rep")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert report.returncode == 0, report.stderr
    assert "Traceback" not in report.stderr
    warnings = [line for line in report.stderr.splitlines() if "warning" in line]
    assert any("truncated" in line for line in warnings), report.stderr
    assert any((tmp_path / "rep").iterdir())
