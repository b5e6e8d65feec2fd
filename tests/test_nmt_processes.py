"""No orphans, no ghosts, a finished log on SIGTERM (node processes over python-can-remote).

* SIGKILL of the ``bess-hil run --processes`` parent: 3 s later no process of the run is alive
  (its node processes and its python-can-remote server, found by scanning /proc).
* A SIGSTOPped node that the simulator dropped sends nothing but its stopped heartbeat after
  the NMT stop; after SIGCONT it discards what queued, stops by itself, is reset by the
  simulator and rejoins through its boot-up (events in the log; its neighbours count it).
* SIGTERM of an in-process ``bess-hil run``: exit 130 with a finished log (MCAP summary and
  footer; it reads back).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import pytest
from childproc import wait_for_partial_log
from scenario_files import shortened

from bus_sim.logs.log_trace import load_run
from bus_sim.mcaplog import iter_json
from bus_sim.runners import run_processes
from bus_sim.runners.processes import free_port
from dbc.codec import get_codec
from hil_scenarios.loader import loads_scenario

pytestmark = pytest.mark.wallclock
pytest.importorskip("can_remote", reason="python-can-remote is not installed")

BESS_HIL = [sys.executable, "-m", "bus_sim"]


def _pids_with(*markers: str) -> list[int]:
    """Running (not zombie) processes whose command line holds every marker."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as fh:
                cmd = fh.read()
            with open(f"/proc/{entry}/stat") as fh:
                state = fh.read().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z" and all(m.encode() in cmd for m in markers):
            out.append(int(entry))
    return out


def _case1(tmp_path, duration_h: float, name: str):
    path = shortened("case1", tmp_path, duration_h, name)
    return path, loads_scenario(path.read_text(), source=str(path), name=name)


def test_sigkill_of_the_run_leaves_no_process_of_it_alive(tmp_path):
    path, _ = _case1(tmp_path, 50.0, "orphans")
    port = free_port()
    log = tmp_path / "orphans.mcap"
    run = subprocess.Popen(
        [*BESS_HIL, "run", str(path), "--processes", "-i", "remote", "--remote-port", str(port),
         "-o", str(log), "-q"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        wait_for_partial_log(log, poll_s=0.1)
        time.sleep(0.5)  # ticks are running
        nodes = [p for p in _pids_with(str(path), "node") if p != run.pid]
        server = _pids_with("can_remote", str(port))
        assert len(nodes) == 4 and len(server) == 1, (nodes, server)
        run.kill()
        run.wait()
        killed = time.monotonic()
        while _pids_with(str(path)) + _pids_with("can_remote", str(port)):
            if time.monotonic() - killed > 3.0:
                break
            time.sleep(0.05)
        left = _pids_with(str(path)) + _pids_with("can_remote", str(port))
        print(f"all {len(nodes) + 1} children gone {time.monotonic() - killed:.2f} s after SIGKILL")
        assert left == [], f"alive 3 s after SIGKILL of the run: {left}"
    finally:
        for pid in _pids_with(str(path)) + _pids_with("can_remote", str(port)):
            os.kill(pid, signal.SIGKILL)
        if run.poll() is None:
            run.kill()
            run.wait()


STOP_TICK = 30
PAUSE_S = 4.0


def ns(frame) -> int:
    """A logged frame's time in ns, as the log's times are (events: ``round(t_h * 3.6e12)``).

    Its ``timestamp`` is ``k * period_h * 3600.0`` s (plus wire time), which float rounding
    puts a few ulps off ``k * period_s``: 1950.0000000000002 for the event at 1950 s."""
    return round(frame.timestamp * 1e9)


def test_a_paused_node_sends_nothing_after_its_nmt_stop_and_rejoins_through_boot_up(tmp_path):
    path, scenario = _case1(tmp_path, 4.0, "ghost")
    log = tmp_path / "ghost.mcap"
    marks: dict[str, tuple[int, float]] = {}
    wall: dict[int, float] = {}

    def pause_node3(tick, nodes):
        now = time.monotonic()
        wall[tick] = now
        if tick == STOP_TICK and "stop" not in marks:
            os.kill(nodes[3].pid, signal.SIGSTOP)
            marks["stop"] = (tick, now)
        elif "stop" in marks and "cont" not in marks and now - marks["stop"][1] > PAUSE_S:
            os.kill(nodes[3].pid, signal.SIGCONT)
            marks["cont"] = (tick, now)

    # python-can-remote: a SIGSTOPped node's frames wait at the server and in its socket, to
    # discard at once on SIGCONT; but an NMT stop sent just before SIGCONT (when the loss took
    # a tick longer to detect) may reach the node after the discard, as over zmq the proxy's
    # I/O thread may hand it over late: the node, stopped by itself, then obeys it too (stop=1)
    run = run_processes(
        scenario, str(log), interface="remote", reply_timeout_s=1.0, on_tick=pause_node3
    )
    assert "cont" in marks, "the run ended before the node was resumed"
    assert run.result.ticks == scenario.timing.n_ticks + 1 and not run.result.interrupted
    assert [lost.node for lost in run.lost] == [3], (run.lost, [n.stderr_text() for n in run.nodes])
    events = [(t, r) for _, t, r in iter_json(str(log), "/sim/events")]
    guard = {"watchdog", "plant_clamp"}  # the converter's own reaction to the missing Cmd frames
    kinds = [
        (r["kind"], r.get("detail", {}).get("command"))
        for _, r in events
        if r["node"] == 3 and r["kind"] not in guard
    ]
    # the master repeats its reset (every 10 ticks) until the node boots: once or more
    resets = [i for i, e in enumerate(kinds) if e == ("nmt", "reset_node")]
    assert resets and resets == list(range(resets[0], resets[0] + len(resets))), kinds
    assert kinds[: resets[0] + 1] + kinds[resets[-1] + 1 :] == [
        ("heartbeat_loss", None),
        ("nmt", "stop"),
        ("node_loss", None),
        ("nmt", "reset_node"),
        ("boot_up", None),
        ("nmt", "start"),
        ("node_rejoin", None),
    ], "\n".join(f"{t // 10**9} {r['kind']} {r.get('detail')}" for t, r in events if r["node"] == 3)
    boot_t_ns = next(t for t, r in events if r["kind"] == "boot_up")
    codec = get_codec()
    frames = load_run(str(log), keep_frames=True).frames
    stop = next(f for f in frames if f.arbitration_id == 0 and bytes(f.data) == b"\x02\x03")
    stop_ns = ns(stop)
    own = {codec.frame_id(k, 3): k for k in ("Est", "Cmd", "Diag", "Heartbeat")}
    # the master hears the stopped heartbeat, resets the node and hears its boot-up often in
    # one tick: heartbeat and boot-up then carry the same instant, compared in the log's ns
    between = [f for f in frames if f.arbitration_id in own and stop_ns <= ns(f) <= boot_t_ns]
    # after the stop, until its boot-up: no Est, Cmd or Diag; its stopped heartbeat only
    assert [own[f.arbitration_id] for f in between if own[f.arbitration_id] != "Heartbeat"] == [], (
        stop.timestamp,
        boot_t_ns,
        [(own[f.arbitration_id], f.timestamp, bytes(f.data).hex()) for f in between],
        run.nodes[2].stderr_text(),
    )
    assert between and all(bytes(f.data) == b"\x04" for f in between), (
        stop_ns,
        boot_t_ns,
        [f.timestamp for f in frames if f.arbitration_id in own and bytes(f.data) == b"\x04"],
    )
    # rejoined: its Cmd frames again after the boot-up, to the end
    cmd3 = codec.frame_id("Cmd", 3)
    after = [f for f in frames if f.arbitration_id == cmd3 and ns(f) > boot_t_ns]
    last_tick = scenario.timing.n_ticks
    assert after and after[-1].timestamp >= last_tick * scenario.timing.period_s
    trace = load_run(str(log)).trace
    assert trace.alive[-1].all()
    # the node: paused (its clock jumped), discarded its stale queue, reset and started again
    err3 = run.nodes[2].stderr_text()
    nmt3 = r"nmt state=operational reset_node=1 start=2 (stop=1 )?self_stops=1 jumps=1 "
    assert re.search(nmt3, err3), err3
    discarded = int(re.search(r"discarded=(\d+)", err3).group(1))
    assert discarded > 0
    for nid in scenario.neighbours(3):  # the neighbours saw the boot-up
        assert "neighbour_boot_ups=1" in run.nodes[nid - 1].stderr_text()
    boot_tick = round(boot_t_ns / 1e9 / scenario.timing.period_s)
    cont_tick, cont_wall = marks["cont"]
    rejoin_s = wall.get(boot_tick + 1, cont_wall) - cont_wall
    print(
        f"paused {cont_wall - marks['stop'][1]:.2f} s; {len(between)} stopped heartbeats and 0 "
        f"Est/Cmd/Diag after the NMT stop; {discarded} stale frames discarded; rejoined "
        f"{boot_tick - cont_tick} ticks ({rejoin_s:.3f} s) after SIGCONT"
    )


def test_sigterm_of_an_in_process_run_gives_a_finished_log(tmp_path):
    from mcap.reader import make_reader

    path, _ = _case1(tmp_path, 400.0, "term")
    log = tmp_path / "term.mcap"
    proc = subprocess.Popen(
        [*BESS_HIL, "run", str(path), "-o", str(log), "-q"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        wait_for_partial_log(log, poll_s=0.05)
        time.sleep(1.0)
        assert proc.poll() is None, "the run ended before SIGTERM"
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "[interrupted]" in out and f"log: {log}" in out, out
    with open(log, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.statistics.message_count > 0
    assert log.read_bytes()[-8:] == b"\x89MCAP0\r\n"  # the footer's magic: the file is closed
    assert load_run(str(log)).trace.t.size > 1
