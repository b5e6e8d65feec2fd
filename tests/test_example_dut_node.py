"""examples/dut_node.py: a node written from docs/PROTOCOL.md, importing nothing of bess-hil.

* The example itself: at most 300 lines, and its imports are the standard library, python-can,
  cantools and numpy only.
* In process: fed what stock node 3 of Case 1 is fed (the four stock nodes' frames, with a
  neighbour silent for 6 ticks, a forged Est that drives the funnel out and re-opens it, an
  NMT reset and a stray Sync ahead), it answers every frame with the stock node's frames,
  byte for byte; with a gain off by one it does not (the comparison can fail).
* Over ZeroMQ (the README's "Testing your own node"): Case 1, ``bess-hil sim --duration-h
  0.3`` (109 ticks), against stock ``bess-hil node`` processes 1, 2, 4 and the example as node
  3, its parameters from ``bess-hil node --print-config``, on a private ``bess-hil broker``:
  ``--check`` passes and ``bess-hil rerun`` of the log reports identical.

Lockstep: the run does not depend on wall-clock timing (``--timeout`` is generous), so it is
not marked wallclock (like tests/test_sim_external_bad_crc.py, whose harness this copies).
"""

from __future__ import annotations

import ast
import importlib.util
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from bms_node.node import BmsNode, NodeConfig
from bus_sim.logs.log_trace import load_run
from dbc.codec import get_codec
from hil_scenarios import SCENARIO_DIR
from hil_scenarios.loader import load_scenario
from hil_scenarios.node_params import node_params

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "dut_node.py"
BESS_HIL = [sys.executable, "-m", "bus_sim"]
DUT_ID = 3
HOURS = 0.3
STARTUP_S = 30.0
SIM_TIMEOUT_S = 180.0
STOP_S = 20.0
ALLOWED_IMPORTS = {
    "argparse", "itertools", "json", "math", "signal", "sys", "time", "pathlib",
    "can", "can.cli", "cantools", "numpy",
}  # fmt: skip


def _example():
    spec = importlib.util.spec_from_file_location("dut_node", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_example_is_short_and_imports_nothing_of_bess_hil():
    text = EXAMPLE.read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 300
    imported = set()
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Import):
            imported |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            imported.add(node.module)
    assert imported <= ALLOWED_IMPORTS, imported - ALLOWED_IMPORTS


# ---------------------------------------------------------------------------- in process
def _frames(msgs: list[can.Message]) -> list[tuple[int, bytes]]:
    return [(m.arbitration_id, bytes(m.data)) for m in msgs]


def _feed_case1(params: dict, ticks: int = 250) -> tuple[int | None, BmsNode]:
    """Stock nodes 1, 2, 4 and, as node 3, both the stock node and the example (from
    ``params``); returns the first tick at which their answers differ (None: never)."""
    dut = _example()
    scenario = load_scenario(SCENARIO_DIR / "case1.toml")
    codec = get_codec()
    others = {n: BmsNode(NodeConfig.from_scenario(scenario, n)) for n in (1, 2, 4)}
    stock = BmsNode(NodeConfig.from_scenario(scenario, DUT_ID))
    stock.nmt.hold_for_start()  # as a node process: pre-operational until Start
    stock.announce = True
    mine = dut.Node(params, dut.Frames(dut.DBC))
    period = params["timing"]["period_ms"]
    tick = None

    def to_node3(msg: can.Message) -> list[can.Message]:
        theirs = stock.on_frame(msg) if stock.wants(msg.arbitration_id) else []
        ours = mine.on_frame(msg)
        if _frames(ours) != _frames(theirs):
            raise AssertionError(tick)
        return theirs

    def to_others(msgs: list[can.Message]) -> list[can.Message]:
        out = []
        for m in msgs:
            for node in others.values():
                if node.wants(m.arbitration_id):
                    out += node.on_frame(m)
        return out

    try:
        to_node3(can.Message(arbitration_id=0, data=bytes([1, 0]), is_extended_id=False))
        for tick in range(ticks):
            sent = []
            for n in scenario.nodes:
                meas = {
                    "SoC": round(n.soc0 - 2e-4 * tick * (1 + n.id / 10), 5),
                    "Load": round(0.05 + 0.005 * n.id + 0.03 * math.sin(0.3 * tick + n.id), 5),
                }
                sent.append(codec.encode("Meas", n.id, meas, counter=tick))
            sent.append(codec.encode("Sync", None, {"Tick": tick, "PeriodMs": period}))
            replies = to_others(sent)
            for m in sent:
                replies += to_node3(m)
            if 50 <= tick < 56:  # node 2 silent: dropped from the coupling, then back
                replies = [m for m in replies if m.arbitration_id != 0x182]
            if tick == 120:  # a forged Est of node 4: the funnel escapes and re-opens
                forged = {"PowerEstimate": 0.9, "SocEstimate": 0.1}
                replies = [codec.encode("Est", 4, forged, counter=tick)
                           if m.arbitration_id == 0x184 else m for m in replies]  # fmt: skip
            if tick == 200:  # NMT reset of node 3: boot-up, state cleared
                to_node3(can.Message(arbitration_id=0, data=bytes([0x81, 3]), is_extended_id=False))
            if tick == 230:  # a stray Sync 5 ticks ahead: dropped
                to_node3(codec.encode("Sync", None, {"Tick": tick + 5, "PeriodMs": period}))
            to_others(replies)
            for m in replies:
                to_node3(m)
    except AssertionError as exc:
        return exc.args[0], stock
    return None, stock


def test_the_example_answers_every_frame_as_the_stock_node():
    scenario = load_scenario(SCENARIO_DIR / "case1.toml")
    first, stock = _feed_case1(node_params(scenario, DUT_ID))
    assert first is None, f"the example differs from the stock node at tick {first}"
    # the run went through what it was meant to: escapes, a re-opened funnel, drops
    assert stock.violations and stock.neighbours[4].widen_power[0] > 0
    assert dict(stock.drops) == {"stale_counter": 1, "sync_ahead": 1}


def test_the_comparison_sees_a_gain_off_by_one():
    params = node_params(load_scenario(SCENARIO_DIR / "case1.toml"), DUT_ID)
    params["estimator"]["soc"]["k_r"] += 1.0
    first, _ = _feed_case1(params)
    assert first is not None  # (tick 74: the SoC channel's z is small, its leak slow)


# ---------------------------------------------------------------------------- over ZeroMQ
def _stop(proc: subprocess.Popen, wait_s: float = 0.0) -> None:
    """After ``wait_s`` for it to end by itself (a node ends on the simulator's RunEnd),
    SIGTERM, then kill after STOP_S; always reaped."""
    try:
        proc.wait(wait_s)
    except subprocess.TimeoutExpired:
        pass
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


def _print_config(scenario: Path, node_id: int, out: Path, env: dict) -> None:
    """``bess-hil node --node-id N SCENARIO --print-config > out``."""
    cmd = [*BESS_HIL, "node", "--node-id", str(node_id), str(scenario), "--print-config"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=env)
    assert done.returncode == 0, done.stderr
    out.write_text(done.stdout, encoding="utf-8")


@pytest.fixture(scope="module")
def dut_run(tmp_path_factory) -> dict:
    """Case 1 (0.3 h): ``bess-hil sim`` against stock nodes 1, 2, 4 and the example as node 3."""
    directory = tmp_path_factory.mktemp("dut")
    scenario = SCENARIO_DIR / "case1.toml"
    sock = directory / "bus"
    assert len(str(sock)) < 90, sock  # unix socket paths are limited to ~107 bytes
    channel = f"ipc://{sock}"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    config = directory / "node3.json"
    log = directory / "run.mcap"
    procs: list[subprocess.Popen] = []
    nodes: dict[int, subprocess.Popen] = {}
    errs = {nid: directory / f"node{nid}.err" for nid in (1, 2, 3, 4)}
    try:
        broker = subprocess.Popen(
            [*BESS_HIL, "broker", channel],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
        )  # fmt: skip
        procs.append(broker)
        _print_config(scenario, DUT_ID, config, env)  # while the broker binds
        _wait_for([Path(f"{sock}.pub"), Path(f"{sock}.sub")], broker, STARTUP_S)
        for nid in (1, 2, 3, 4):
            if nid == DUT_ID:  # the README's command, python-can's bus options
                argv = [sys.executable, str(EXAMPLE), str(config), "--interface", "zmq",
                        "--channel", channel]  # fmt: skip
            else:
                argv = [*BESS_HIL, "node", "--node-id", str(nid), str(scenario), "-i", "zmq",
                        "-c", channel]  # fmt: skip
            with open(errs[nid], "w") as err:
                nodes[nid] = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=err, env=env)
            procs.append(nodes[nid])
        sim = subprocess.run(
            [*BESS_HIL, "sim", str(scenario), "-o", str(log), "-i", "zmq", "-c", channel, "-q",
             "--check", "--duration-h", str(HOURS), "--timeout", "30",
             "--startup-timeout", str(STARTUP_S)],
            capture_output=True, text=True, timeout=SIM_TIMEOUT_S, env=env,
        )  # fmt: skip
        for proc in nodes.values():  # they end on RunEnd, within 2 s
            _stop(proc, wait_s=5.0)
    finally:
        for proc in reversed(procs):  # nodes first, the broker last
            _stop(proc)
    assert log.exists(), f"no log (exit {sim.returncode}):\n{sim.stdout}\n{sim.stderr}"
    rerun = subprocess.run(
        [*BESS_HIL, "rerun", str(log)], capture_output=True, text=True, timeout=120, env=env
    )
    return {
        "sim": sim,
        "rerun": rerun,
        "log": load_run(str(log)),
        "n_ticks": round(HOURS * 3600 / load_scenario(scenario).timing.period_s) + 1,
        "stderr": {nid: p.read_text() for nid, p in errs.items()},
        "codes": {nid: p.returncode for nid, p in nodes.items()},
        "config": json.loads(config.read_text()),
        "scenario": scenario,
    }


def test_sim_with_the_example_as_node_3_passes_check(dut_run):
    sim = dut_run["sim"]
    assert sim.returncode == 0, sim.stdout + sim.stderr
    assert dut_run["codes"] == {1: 0, 2: 0, 3: 0, 4: 0}, dut_run["stderr"]
    assert "dut_node 3: frames dropped {}" in dut_run["stderr"][DUT_ID], dut_run["stderr"]
    log = dut_run["log"]
    assert not log.drops, log.drops  # the simulator took every frame of the example
    n = dut_run["n_ticks"]
    assert log.frame_counts["Cmd"] == log.frame_counts["Est"] == 4 * n, log.frame_counts
    assert "rejected by the simulator" not in sim.stdout, sim.stdout


def test_rerun_of_the_log_is_identical(dut_run):
    """The stock node re-run on the log's frames sends what the example sent, byte for byte:
    Est, Cmd, Diag and Heartbeat of node 3 included."""
    rerun = dut_run["rerun"]
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert ": identical; 4 nodes (ppc), " in rerun.stdout, rerun.stdout
    n = dut_run["n_ticks"]
    diags = 4 * len(range(0, n, 10))
    assert f"(Est {4 * n}, Cmd {4 * n}, Diag {diags}, Heartbeat {diags})" in rerun.stdout


def test_the_config_is_the_node_params_dict(dut_run):
    """What the example read is node_params' dict of the run's scenario, as JSON."""
    scenario = load_scenario(dut_run["scenario"])
    assert dut_run["config"] == json.loads(json.dumps(node_params(scenario, DUT_ID)))
