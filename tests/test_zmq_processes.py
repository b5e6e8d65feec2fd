"""``run --processes`` over ZeroMQ (the default): node processes on a proxy of ours on a
private ipc:// endpoint equal the in-process run tick by tick, and nodes over
tcp://127.0.0.1 equal nodes over ipc://; every bus reports its sequence gaps (none)."""

from __future__ import annotations

import re
import socket

import numpy as np
import pytest
from scenario_files import shortened

from bus_sim.analysis.metrics import compute
from bus_sim.cli import main
from bus_sim.logs.log_trace import load_run
from bus_sim.runners import run_in_loop, run_processes
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario

# wall-clock timing (node processes): run alone, not beside other tests
pytestmark = pytest.mark.wallclock

TRACES = ("phat", "ehat", "power", "soc")


@pytest.fixture(scope="module")
def case1_short(tmp_path_factory):
    """Case 1 cut to 1 h (361 ticks: tick-by-tick equality needs no settled window)."""
    return load_scenario(shortened("case1", tmp_path_factory.mktemp("scenario"), 1.0))


@pytest.fixture(scope="module")
def inprocess(tmp_path_factory, case1_short):
    log = tmp_path_factory.mktemp("inproc") / "inprocess.mcap"
    run_in_loop(case1_short, str(log))
    return load_run(str(log))


@pytest.fixture(scope="module")
def over_ipc(tmp_path_factory, case1_short):
    log = tmp_path_factory.mktemp("ipc") / "ipc.mcap"
    run = run_processes(case1_short, str(log))
    return run, load_run(str(log))


def _no_gaps(run) -> None:
    assert any(re.search(r"simulator bus: \d+ frames sent, \d+ received, 0 lost", m)
               for m in run.messages), run.messages  # fmt: skip
    for node in run.nodes:
        err = node.stderr_text()
        assert node.proc.returncode == 0, err
        assert re.search(
            rf"node {node.node_id}: zmq bus: \d+ frames sent, [1-9]\d* received, 0 lost", err
        ), err


def test_processes_over_zmq_equal_the_in_process_run_tick_by_tick(over_ipc, inprocess):
    run, logged = over_ipc
    assert run.interface == "zmq" and run.channel.startswith("ipc://") and run.server_url
    assert not run.lost and not run.early_exits
    _no_gaps(run)
    for name in TRACES:
        assert np.array_equal(getattr(logged.trace, name), getattr(inprocess.trace, name)), name
    m = compute(logged.trace, logged.scenario)
    # repr: nan where 1 h is too short for a metric
    assert repr(m) == repr(compute(inprocess.trace, inprocess.scenario)) and m.funnel_held


def test_nodes_over_tcp_loopback_equal_nodes_over_ipc(tmp_path, over_ipc, case1_short):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = tmp_path / "tcp.mcap"
    run = run_processes(case1_short, str(log), channel=f"tcp://127.0.0.1:{port}",
                        start_broker=True)  # fmt: skip
    assert run.channel == f"tcp://127.0.0.1:{port}" and not run.lost
    _no_gaps(run)
    tcp, ipc = load_run(str(log)), over_ipc[1]
    for name in TRACES:
        assert np.array_equal(getattr(tcp.trace, name), getattr(ipc.trace, name)), name
    assert tcp.frame_counts == ipc.frame_counts


def test_run_cli_processes_default_is_zmq(tmp_path, capsys):
    path = shortened("case1", tmp_path, 0.5, "short")
    log = tmp_path / "z.mcap"
    code = main(["run", str(path), "--processes", "-o", str(log), "-q"])
    out, err = capsys.readouterr()
    assert code == 0, out + err
    assert re.search(
        r"4 node processes, lockstep, on zmq ipc://\S+/bus \(broker started by us\)", out
    ), out
    assert re.search(r"simulator bus: \d+ frames sent, \d+ received, 0 lost", err), err


def test_run_cli_zmq_channel_without_a_broker_is_one_line(tmp_path, capsys):
    code = main(["run", str(shipped("case1")), "--processes", "-i", "zmq", "-c", f"ipc://{tmp_path}/none",
                 "--bus-kwargs", "ready_timeout=0.5", "-o", str(tmp_path / "x.mcap"), "-q"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0
    assert (
        err[-1].startswith("bess-hil: error: cannot open zmq bus") and "bess-hil broker" in err[-1]
    )
