"""Separate processes: ``bess-hil node`` x 4 and ``bess-hil sim`` over python-can-remote.

The websocket server (PyPI python-can-remote) hosts a python-can virtual bus and binds to
127.0.0.1 only. Lockstep across processes is SYNC-driven, so the log's estimates equal the
in-process run's tick by tick.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scenario_files import shortened

from bus_sim.analysis.metrics import compute
from bus_sim.logs.log_trace import load_run
from bus_sim.runners import run_in_loop
from hil_scenarios.loader import load_scenario

# wall-clock timing (real time, node processes): run alone, not beside other tests
pytestmark = pytest.mark.wallclock

pytest.importorskip("can_remote", reason="python-can-remote is not installed")
BESS_HIL = [sys.executable, "-m", "bus_sim"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(port: int, timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise TimeoutError(f"python-can-remote server did not listen on 127.0.0.1:{port}")


def test_case1_lockstep_in_separate_processes_equals_in_process(tmp_path: Path):
    # 1 h of Case 1 (361 ticks: tick-by-tick equality needs no settled window); Case 1 over
    # node processes and python-can-remote against the paper's bounds: test_processes_run.py
    scenario_path = str(shortened("case1", tmp_path, 1.0))
    port = _free_port()
    url = f"ws://127.0.0.1:{port}/"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    server = subprocess.Popen(
        [sys.executable, "-m", "can_remote", "-i", "virtual", "-c", f"t{port}", "-H", "127.0.0.1",
         "-p", str(port)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
    )  # fmt: skip
    nodes: list[subprocess.Popen] = []
    try:
        _wait_port(port)
        for nid in (1, 2, 3, 4):
            nodes.append(
                subprocess.Popen(
                    [
                        *BESS_HIL,
                        "node",
                        "--node-id",
                        str(nid),
                        scenario_path,
                        "-i",
                        "remote",
                        "-c",
                        url,
                    ],
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.PIPE,
                    env=env,
                    text=True,
                )  # fmt: skip
            )
        log = tmp_path / "processes.mcap"
        sim = subprocess.run(
            [*BESS_HIL, "sim", scenario_path, "-o", str(log), "-i", "remote", "-c", url, "-q"],
            capture_output=True, text=True, timeout=240, env=env,
        )  # fmt: skip
        assert sim.returncode == 0, sim.stderr
        for proc in nodes:
            proc.send_signal(signal.SIGTERM)
        for proc in nodes:
            _, err = proc.communicate(timeout=20)
            assert proc.returncode == 0, err  # clean shutdown on SIGTERM
            assert "0 dropped" in err
    finally:
        for proc in [*nodes, server]:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    separate = load_run(str(log))
    inproc_log = tmp_path / "inprocess.mcap"
    run_in_loop(load_scenario(scenario_path), str(inproc_log))
    inproc = load_run(str(inproc_log))
    for name in ("phat", "ehat", "power", "soc"):
        assert np.array_equal(getattr(separate.trace, name), getattr(inproc.trace, name)), name
    m_sep = compute(separate.trace, separate.scenario)
    m_in = compute(inproc.trace, inproc.scenario)
    assert repr(m_sep) == repr(m_in)  # (nan where 1 h is too short for a metric)
    assert m_sep.funnel_held
