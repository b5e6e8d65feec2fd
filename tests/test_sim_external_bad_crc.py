"""``bess-hil sim`` against an external node whose E2E CRC is computed wrongly.

A private ``bess-hil broker`` on ipc://, ``bess-hil node`` processes for nodes 1, 2 and 4 of
Case 1 (cut to 0.5 h: 181 ticks) and, as node 3, a third-party program
(tests/external_nodes/bad_crc_node.py) that behaves like bess-hil's node but takes the data
ID big-endian into every Est, Cmd and Diag CRC. The simulator must drop every one of those
frames as ``bad_crc`` (and nothing else), name node 3 and the reason on stdout, and fail
``--check``; with a stock ``bess-hil node`` as node 3 the same run is clean.

Lockstep: the run does not depend on timing (``--timeout`` is generous), so it is not marked
wallclock.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from scenario_files import shortened

from bus_sim.logs.log_trace import LoggedRun, load_run
from dbc import e2e
from dbc.codec import get_codec
from dbc.errors import DecodeError
from hil_scenarios.loader import load_scenario

BESS_HIL = [sys.executable, "-m", "bus_sim"]
BAD_NODE = Path(__file__).parent / "external_nodes" / "bad_crc_node.py"
HOURS = 0.5
BAD_ID = 3
#: node 3's E2E frames: Est, Cmd, Diag
BAD_FRAME_IDS = {0x180 + BAD_ID: "Est", 0x280 + BAD_ID: "Cmd", 0x380 + BAD_ID: "Diag"}
STARTUP_S = 30.0  # broker sockets, then each process's own
SIM_TIMEOUT_S = 180.0
STOP_S = 20.0


@dataclass
class SimRun:
    returncode: int
    stdout: str
    stderr: str
    log: LoggedRun
    n_ticks: int
    node_stderr: dict[int, str]
    node_codes: dict[int, int | None]
    wall_s: float
    log_path: Path


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM, then kill after STOP_S; always reaped."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(STOP_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(STOP_S)


def _wait_for(paths: list[Path], proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not all(p.exists() for p in paths):
        if proc.poll() is not None:
            raise RuntimeError(f"bess-hil broker exited with {proc.returncode}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"bess-hil broker did not bind {[str(p) for p in paths]}")
        time.sleep(0.05)


def _run_case1(directory: Path, node3: list[str]) -> SimRun:
    """Case 1 (0.5 h) with nodes 1, 2, 4 stock and ``node3`` (argv before the scenario)."""
    scenario = str(shortened("case1", directory, HOURS))
    sock = directory / "bus"
    assert len(str(sock)) < 90, sock  # unix socket paths are limited to ~107 bytes
    channel = f"ipc://{sock}"
    bus = ["-i", "zmq", "-c", channel]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    log_path = directory / "run.mcap"
    procs: list[subprocess.Popen] = []
    nodes: dict[int, subprocess.Popen] = {}
    errs: dict[int, Path] = {}
    t0 = time.monotonic()
    try:
        broker = subprocess.Popen(
            [*BESS_HIL, "broker", channel],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
        )  # fmt: skip
        procs.append(broker)
        _wait_for([Path(f"{sock}.pub"), Path(f"{sock}.sub")], broker, STARTUP_S)
        for nid in (1, 2, 3, 4):
            argv = node3 if nid == BAD_ID else [*BESS_HIL, "node", "--node-id", str(nid)]
            errs[nid] = directory / f"node{nid}.err"
            with open(errs[nid], "w") as err:
                nodes[nid] = subprocess.Popen(
                    [*argv, scenario, *bus], stdout=subprocess.DEVNULL, stderr=err, env=env
                )
            procs.append(nodes[nid])
        sim = subprocess.run(
            [*BESS_HIL, "sim", scenario, "-o", str(log_path), *bus, "-q", "--check",
             "--timeout", "30", "--startup-timeout", str(STARTUP_S)],
            capture_output=True, text=True, timeout=SIM_TIMEOUT_S, env=env,
        )  # fmt: skip
        wall_s = time.monotonic() - t0
        for proc in nodes.values():
            _stop(proc)
    finally:
        for proc in reversed(procs):  # nodes first, the broker last
            _stop(proc)
    assert log_path.exists(), f"no log (exit {sim.returncode}):\n{sim.stdout}\n{sim.stderr}"
    return SimRun(
        returncode=sim.returncode,
        stdout=sim.stdout,
        stderr=sim.stderr,
        log=load_run(str(log_path), keep_frames=True),
        n_ticks=load_scenario(scenario).timing.n_ticks + 1,
        node_stderr={nid: p.read_text() for nid, p in errs.items()},
        node_codes={nid: p.returncode for nid, p in nodes.items()},
        wall_s=wall_s,
        log_path=log_path,
    )


@pytest.fixture(scope="module")
def bad_run(tmp_path_factory) -> SimRun:
    return _run_case1(tmp_path_factory.mktemp("badcrc"), [sys.executable, str(BAD_NODE),
                                                          "--node-id", str(BAD_ID)])  # fmt: skip


@pytest.fixture(scope="module")
def stock_run(tmp_path_factory) -> SimRun:
    return _run_case1(tmp_path_factory.mktemp("stock"),
                      [*BESS_HIL, "node", "--node-id", str(BAD_ID)])  # fmt: skip


def _lines(text: str, start: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith(start)]


def _dropped_by(run: SimRun, nid: int) -> int:
    """The frames node ``nid`` dropped, from its exit report on stderr."""
    found = re.search(r"\d+ frames received, \d+ sent, (\d+) dropped", run.node_stderr[nid])
    assert found, run.node_stderr[nid]
    return int(found.group(1))


def _bad_crc_frames(run: SimRun) -> list:
    """The logged frames the codec drops as bad_crc."""
    codec, bad = get_codec(), []
    for msg in run.log.frames:
        try:
            codec.decode(msg)
        except DecodeError as exc:
            if exc.kind == "bad_crc":
                bad.append(msg)
    return bad


def test_bad_node_frames_are_all_bad_crc_and_only_they(bad_run):
    run = bad_run
    assert run.node_codes == {1: 0, 2: 0, 3: 0, 4: 0}, run.node_stderr  # clean SIGTERM stops
    assert "swapped-data-ID CRC on Est=" in run.node_stderr[BAD_ID], run.node_stderr[BAD_ID]
    drops = run.log.drops
    assert drops["bad_crc"] > 0 and set(drops) == {"bad_crc"}, drops
    bad = _bad_crc_frames(run)
    assert len(bad) == drops["bad_crc"]
    assert {m.arbitration_id for m in bad} <= set(BAD_FRAME_IDS), sorted(
        {hex(m.arbitration_id) for m in bad}
    )
    # every E2E frame node 3 sent is in that set, with the CRC over the byte-swapped data ID
    node3 = [m for m in run.log.frames if m.arbitration_id in BAD_FRAME_IDS]
    assert len(node3) == len(bad)
    for m in node3:
        fid, data = m.arbitration_id, bytes(m.data)
        assert data[0] != e2e.e2e_crc(fid, data)
        assert data[0] == e2e.e2e_crc(((fid & 0xFF) << 8) | (fid >> 8), data)
    kinds = {kind: sum(m.arbitration_id == fid for m in node3)
             for fid, kind in BAD_FRAME_IDS.items()}  # fmt: skip
    # one Est and one Cmd per tick (the simulator waits for each Cmd), a Diag every 10 ticks
    assert kinds["Cmd"] == kinds["Est"] == run.n_ticks, kinds
    assert kinds["Diag"] >= run.n_ticks // 10 - 1, kinds
    # the simulator accepted none of them: node 3 never counted as answering
    assert run.log.frame_counts["Cmd"] == 3 * run.n_ticks, run.log.frame_counts
    # a real node otherwise: it took in every Sync, Meas and neighbours' Est; its ring
    # neighbours 2 and 4 dropped each of its Est frames, node 1 (not a neighbour) nothing
    assert _dropped_by(run, BAD_ID) == 0
    assert f"Est={kinds['Est']} Cmd={kinds['Cmd']} Diag=" in run.node_stderr[BAD_ID]
    assert {j: _dropped_by(run, j) for j in (1, 2, 4)} == {1: 0, 2: run.n_ticks, 4: run.n_ticks}


def test_sim_names_the_node_and_the_reason(bad_run):
    lines = _lines(bad_run.stdout, "rejected by the simulator:")
    assert len(lines) == 1, bad_run.stdout
    line, n = lines[0], bad_run.log.drops["bad_crc"]
    assert "node 3" in line and "bad_crc" in line, line
    assert f"node 3: bad_crc {n}" in line, (line, n)
    assert not any(f"node {j}" in line for j in (1, 2, 4)), line


def test_sim_check_fails(bad_run):
    assert bad_run.returncode == 1, bad_run.stdout + bad_run.stderr


def test_sim_verdict_is_outside(bad_run):
    verdicts = _lines(bad_run.stdout, "verdict")
    assert len(verdicts) == 1 and "outside" in verdicts[0], bad_run.stdout


def test_stock_node_3_run_is_clean(stock_run):
    run = stock_run
    assert run.node_codes == {1: 0, 2: 0, 3: 0, 4: 0}, run.node_stderr
    assert not run.log.drops, run.log.drops
    assert {j: _dropped_by(run, j) for j in (1, 2, 3, 4)} == dict.fromkeys((1, 2, 3, 4), 0)
    assert not _bad_crc_frames(run)
    assert run.log.frame_counts["Cmd"] == 4 * run.n_ticks, run.log.frame_counts
    assert not _lines(run.stdout, "rejected by the simulator:"), run.stdout
    assert run.returncode == 0, run.stdout + run.stderr
    verdicts = _lines(run.stdout, "verdict")
    assert len(verdicts) == 1 and "outside" not in verdicts[0], run.stdout


def metrics_block(text: str) -> list[str]:
    """The metrics table, coverage, ticks and loss lines a summary prints (run, sim, report)."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("metrics from the log"))
    end = next(i for i, line in enumerate(lines) if i > start and line.startswith("ticks:"))
    losses = [line for line in lines[end:] if line.startswith("loss: ")]
    return [line.rstrip() for line in lines[start : end + 1]] + losses


@pytest.mark.parametrize("which", ["bad_run", "stock_run"])
def test_report_prints_the_metrics_sim_printed(which, request, tmp_path):
    run = request.getfixturevalue(which)
    report = subprocess.run(
        [*BESS_HIL, "report", str(run.log_path), "-o", str(tmp_path / "rep")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert report.returncode == 0, report.stderr
    assert metrics_block(report.stdout) == metrics_block(run.stdout)


def test_sim_gives_the_neighbours_drops_from_their_diag(bad_run, stock_run):
    """Node 3's ring neighbours (2 and 4) drop its Est; they say so in their Diag, and sim
    prints it (the nodes run in other processes: their Diag is the only source)."""
    line = next(
        (x for x in bad_run.stdout.splitlines() if x.startswith("dropped by the nodes")), None
    )
    assert line is not None, bad_run.stdout
    assert "node 2: " in line and "node 4: " in line and "node 1: " not in line
    assert not any(x.startswith("dropped by the nodes") for x in stock_run.stdout.splitlines())
