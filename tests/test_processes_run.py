"""``bess-hil run --processes``: node processes started, collected and cleaned up by us.

The kill test: Case 1 cut to 4.5 h in lockstep over python-can-remote on 127.0.0.1; node 3's
process is killed with SIGKILL at t = 2 h (tick 720). The simulator declares it lost within the
scenario's ``silence_ticks`` (a ``heartbeat_loss`` event in the log) and stops waiting for it,
its neighbours drop it within the same number of periods, the others re-converge over the
remaining nodes (Case 3 behaviour, metrics from the log within the paper's bounds) and the run
finishes.
"""

from __future__ import annotations

import os
import signal

import pytest
from childproc import wait_for_partial_log
from scenario_files import shortened

from bus_sim.analysis.metrics import compute
from bus_sim.cli import main
from bus_sim.core.liveness import logged_losses, with_detected_losses
from bus_sim.logs.log_trace import load_run
from bus_sim.mcaplog import iter_json
from bus_sim.runners import run_processes
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario

# wall-clock timing (real time, node processes): run alone, not beside other tests
pytestmark = pytest.mark.wallclock

pytest.importorskip("can_remote", reason="python-can-remote is not installed")

KILL_TICK = 720  # 2 h: the funnel settles at 3.55 h, the last 0.95 h is judged on the bounds


def test_sigkilled_node_is_dropped_and_the_others_reconverge(tmp_path):
    scenario = load_scenario(shortened("case1", tmp_path, 4.5))
    silence = scenario.timing.silence_ticks
    log = tmp_path / "kill.mcap"
    killed = {}

    def kill_node3(tick, nodes):
        if tick == KILL_TICK and not killed:
            os.kill(nodes[3].pid, signal.SIGKILL)
            killed[3] = tick

    # 2 s: a live node on a loaded machine answers well within it; the dead one costs
    # silence_ticks of them, no more
    run = run_processes(scenario, str(log), reply_timeout_s=2.0, on_tick=kill_node3)
    result = run.result
    assert result.ticks == scenario.timing.n_ticks + 1 and not result.interrupted
    # the process is reported with its exit code, the others end cleanly on SIGTERM
    assert run.early_exits == {3: -signal.SIGKILL}, run.early_exits
    assert any("node 3" in m and "(SIGKILL)" in m for m in run.messages), run.messages
    # its exit is seen at a tick's poll once the kernel has reaped it: a few ms of wall time,
    # within the ticks the simulator waits for its silence anyway
    assert KILL_TICK <= run.nodes[2].exited_at_tick <= KILL_TICK + silence, run.nodes[2]
    for node in run.nodes:
        if node.node_id != 3:
            assert node.proc.returncode == 0, node.stderr_text()
            err = node.stderr_text()
            drops = 1 if node.node_id in scenario.neighbours(3) else 0
            assert f"{drops} neighbour drops" in err, err
    # detected by the simulator within silence_ticks; only those ticks waited for its Cmd
    assert len(run.lost) == 1, run.lost
    [lost] = run.lost
    assert lost.node == 3 and KILL_TICK - 1 <= lost.last_heard <= KILL_TICK, lost
    assert lost.tick - lost.last_heard == silence, lost
    # its Cmd was missed from the kill's tick to the tick it was declared lost: silence_ticks
    # ticks, one more when a frame it sent before its Cmd in the kill's tick (Est, Diag and
    # Heartbeat go first; tick 1800 is a heartbeat tick) was still heard
    assert result.timeouts == lost.tick - KILL_TICK + 1, (result.timeouts, lost)
    assert result.timeouts <= silence + 1, result.timeouts
    [event] = logged_losses(str(log))
    assert event["node"] == 3 and event["t_h"] == pytest.approx(lost.t_h)
    exits = [r for _, _, r in iter_json(str(log), "/sim/events") if r["kind"] == "process_exit"]
    assert [(r["node"], r["detail"]["returncode"]) for r in exits] == [(3, -9)]
    # the neighbours report one live neighbour from the first heartbeat after the drop on
    for nid in scenario.neighbours(3):
        beats = [r for _, _, r in iter_json(str(log), f"/signals/Diag/{nid}")]
        before = [r["Neighbours"] for r in beats if 0 < r["tick"] < KILL_TICK]
        after = [r["Neighbours"] for r in beats if r["tick"] > lost.tick + 1]
        assert set(before) == {2} and after and set(after) == {1}, (nid, set(before), set(after))
    # re-convergence over the remaining nodes, from the log
    logged = load_run(str(log))
    assert not logged.trace.alive[-1, 2] and logged.trace.alive[-1, [0, 1, 3]].all()
    metrics = compute(logged.trace, with_detected_losses(logged.scenario, [event]))
    assert metrics.funnel_held and metrics.violations == 0, metrics
    assert all(metrics.within_bounds.values()), metrics.within_bounds
    assert len(metrics.reach_times_h) == 3


def test_run_cli_processes_case1_lockstep(tmp_path, capsys):
    # 4 h: the funnel settles at 3.55 h, the last 0.45 h is judged on the paper's bounds
    log = tmp_path / "p.mcap"
    code = main(
        [
            "run",
            str(shortened("case1", tmp_path, 4.0)),
            "--processes",
            "-i",
            "remote",
            "-o",
            str(log),
            "--check",
            "-q",
        ]
    )
    out = capsys.readouterr().out
    assert code == 0, out
    assert "4 node processes, lockstep, on remote ws://127.0.0.1:" in out
    assert "(server started by us)" in out and "all within paper bounds" in out
    assert "Sync 1441" in out and "lost" not in out


def test_run_cli_processes_refuses_the_virtual_bus_and_a_missing_channel(tmp_path, capsys):
    case1 = str(shipped("case1"))
    assert (
        main(["run", case1, "--processes", "-i", "socketcan", "-o", str(tmp_path / "x.mcap")]) == 2
    )
    err = capsys.readouterr().err.strip()
    assert err.startswith("bess-hil: error: --processes with interface socketcan: give the channel")


def _processes_running(marker: str) -> list[int]:
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as fh:
                if marker.encode() in fh.read():
                    pids.append(int(entry))
        except OSError:
            continue
    return pids


def test_sigterm_ends_the_run_with_a_finished_log_and_no_child_left(tmp_path):
    import subprocess
    import sys
    import time

    scenario = tmp_path / "case1_sigterm.toml"
    scenario.write_text(shipped("case1").read_text())
    log = tmp_path / "term.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "bus_sim", "run", str(scenario), "--processes", "-o", str(log),
         "-q"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        wait_for_partial_log(log, poll_s=0.1)
        time.sleep(1.0)  # some ticks into the run
        assert _processes_running(str(scenario)), "no node process found"
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "[interrupted]" in out and f"log: {log}" in out
    assert load_run(str(log)).trace.t.size > 1
    assert _processes_running(str(scenario)) == []  # every node process is gone
