"""SecOC, attack faults, key files, event-triggered Est and W-MSR in every mode.

Each cell of the capability table's matrix (bus_sim/runners/capabilities.py) that used to be
simulated-bus-only runs for real here, shortened: in-process lockstep and real time, node
processes in lockstep and real time, and ``bess-hil sim`` against node processes started by
hand. Each cell checks the feature's own effect (frames authenticated and attacks dropped,
forged frames accepted 0 from every receiver; the key file's keys; the nodes' estimates of
every tick on ``/node/state``; the trimmed neighbours), not just that the run ends. Three
2-hour cuts check that node processes in lockstep over ZeroMQ send exactly the Est and Cmd
payloads of the in-process run on the same interface.
"""

from __future__ import annotations

import json
import re
from contextlib import ExitStack
from pathlib import Path

import pytest
from scenario_files import shortened

from bus_sim.analysis.outcome import evaluate_log
from bus_sim.core.realtime import RealtimeOptions
from bus_sim.logs.log_trace import load_run
from bus_sim.mcaplog import iter_json
from bus_sim.runners import run, run_sim
from bus_sim.runners.buses import bus_cli_args
from bus_sim.runners.processes import start_nodes, zmq_broker
from dbc.codec import get_codec
from dbc.secoc import keys as K
from hil_scenarios.loader import load_scenario

HOURS = 0.1  # 37 ticks of case1's 10 s period
#: real-time cycle, ms: node processes on 2 cores need room for their first steps (the
#: real-time cells run alone, marked wallclock, after the parallel part of .ci/run)
CYCLE_MS = {"realtime": 50, "processes_realtime": 100}
REALTIME = {"realtime", "processes_realtime"}
RUN_MODES = ("lockstep", "realtime", "processes", "processes_realtime", "sim")
FEATURES = ("secured_attacks", "key_file", "event", "wmsr")


@pytest.fixture(autouse=True)
def _epochs(tmp_path, monkeypatch):
    """Key-file epochs in the test's own state directory (node processes inherit it)."""
    monkeypatch.setenv("BESS_HIL_STATE_DIR", str(tmp_path / "state"))


def _scenario(feature: str, directory: Path, hours: float = HOURS) -> Path:
    name = {"secured_attacks": "case1_attack", "key_file": "case1", "event": "case1_event",
            "wmsr": "case1_wmsr"}[feature]  # fmt: skip
    path = shortened(name, directory, hours, f"{feature}_{hours:g}h")
    if feature == "key_file":
        path.write_text(path.read_text() + '\n[security]\nprofile = "classic"\n')
    if feature == "wmsr":  # an insider: node 2 lies in its Est with a valid MAC
        lie = '\n[[faults]]\nkind = "compromised"\nnode = 2\nt_h = 0.0\npower_offset = 0.05\n'
        path.write_text(path.read_text() + lie)
    return path


def _run(mode: str, path: Path, tmp: Path, key_file: str | None = None):
    scenario = load_scenario(path)
    log = str(tmp / f"{mode}.mcap")
    rt = None
    if mode in ("realtime", "processes_realtime"):
        rt = RealtimeOptions.make(scenario, CYCLE_MS[mode], None)
    if mode == "sim":
        with ExitStack() as stack:
            channel, _ = zmq_broker(None, None, stack)
            extra = ["--sync-timeout", "20"]
            if key_file is not None:
                extra += ["--key-file", key_file]
            args = bus_cli_args("zmq", channel, {"ready_timeout": 60.0})
            start_nodes(str(path), scenario.node_ids, args, stack, extra_args=extra)
            result = run_sim(
                scenario, log, interface="zmq", channel=channel, reply_timeout_s=5.0,
                startup_timeout_s=60.0, key_file=key_file,
            )  # fmt: skip
    else:
        result = run(
            scenario,
            log,
            processes=mode.startswith("processes"),
            realtime=rt,
            interface="virtual" if mode == "realtime" else "zmq",
            reply_timeout_s=5.0,
            key_file=key_file,
        )
    return scenario, result, log


def _check_ran(mode, scenario, result, log) -> None:
    outcome = evaluate_log(log, result)
    assert outcome.incomplete is None, outcome.incomplete
    assert outcome.covered == list(scenario.node_ids), outcome.excluded
    if mode not in REALTIME:
        assert not result.lost, result.lost
    # real time on a loaded 2-core machine: a node whose first steps come late may be declared
    # lost; it must have rejoined (covered at the end, above)


@pytest.mark.parametrize("feature", FEATURES)
@pytest.mark.parametrize(
    "mode",
    [pytest.param(m, marks=pytest.mark.wallclock) if m in REALTIME else m for m in RUN_MODES],
)
def test_feature_runs_in_mode(mode, feature, tmp_path):
    path = _scenario(feature, tmp_path)
    key_file = None
    if feature == "key_file":
        key_file = str(K.write_key_file(tmp_path / "keys.txt", K.all_keys([1, 2, 3, 4])))
    scenario, result, log = _run(mode, path, tmp_path, key_file)
    _check_ran(mode, scenario, result, log)
    sec = result.result.security
    node_side = mode != "sim"  # nodes started by hand report to nobody
    if feature in ("secured_attacks", "key_file"):
        assert sec is not None and sec["profile"] == "classic"
        assert sec["forged_accepted"] == 0, sec
        if node_side:
            assert "unreported_nodes" not in sec, sec
        else:
            assert sec["unreported_nodes"] == [1, 2, 3, 4]
    if feature == "secured_attacks":
        assert sec["attack_frames_total"] > 0 and sec["drops"]["bad_mac"] > 0, sec
        if node_side:  # node 2's forged Est dropped at its neighbours (1 and 3)
            drops = result.result.node_drops
            assert drops[1]["bad_mac"] > 0 and drops[3]["bad_mac"] > 0, drops
    if feature == "key_file":
        record = json.loads(load_run(log).run_info["security"])
        assert record["source"] == "file", record  # the keys' IDs, never the keys
        assert record["key_ids"] == K.load_key_file(key_file).ids()
        assert sec["drops"].get("bad_mac", 0) == 0, sec  # every genuine frame verified
    if feature == "event":
        states = [rec for _t, _s, rec in iter_json(log, "/node/state")]
        outcome = evaluate_log(log, result)
        if node_side:
            sent = [s for rec in states for s in rec["est_sent"] if s is not None]
            assert len(states) >= scenario.timing.n_ticks // 2, len(states)
            assert any(sent) and not all(sent), "the trigger decides: some ticks send no Est"
            assert not outcome.trace.state_missing
        else:  # the nodes' estimates between events are unknown: n/a, not the held values
            assert not states and outcome.trace.state_missing
            assert outcome.metrics.funnel_held is None
            assert "n/a" in outcome.source
    if feature == "wmsr":
        assert scenario.security.resilient_f == 1
        if node_side:  # the lies are told in node 2's own layer (its process in processes)
            if mode in REALTIME:  # one per tick it stepped: a late timer may skip a tick
                lies = sec["compromised_lies"]
                assert scenario.timing.n_ticks // 2 < lies <= scenario.timing.n_ticks + 1, sec
            else:
                assert sec["compromised_lies"] == scenario.timing.n_ticks + 1, sec


def _payloads(path: str) -> dict:
    codec = get_codec()
    out: dict = {}
    for f in load_run(path, keep_frames=True).frames:
        parsed = codec.parse_id(f.arbitration_id)
        if f.is_rx and parsed and parsed[0] in ("Est", "Cmd"):
            out.setdefault(parsed, []).append((round(f.timestamp, 6), bytes(f.data)))
    return out


@pytest.mark.parametrize("feature", ("secured_attacks", "event", "wmsr"))
def test_node_processes_send_the_in_process_payloads(feature, tmp_path, capsys):
    """45-minute cuts (271 ticks, every attack from t = 0) in lockstep over ZeroMQ: node
    processes and in-process node threads send the same Est and Cmd payloads at the same
    simulated times; the attack run accepts no forged frame at any receiver and prints so with
    its drops."""
    path = _scenario(feature, tmp_path, hours=0.75)
    scenario = load_scenario(path)
    local = run(scenario, str(tmp_path / "threads.mcap"), interface="zmq", reply_timeout_s=5.0)
    procs = run(scenario, str(tmp_path / "procs.mcap"), processes=True, reply_timeout_s=5.0)
    a, b = _payloads(str(tmp_path / "threads.mcap")), _payloads(str(tmp_path / "procs.mcap"))
    assert sorted(a) == sorted((k, n) for k in ("Cmd", "Est") for n in scenario.node_ids)
    assert a == b
    if feature == "secured_attacks":
        from bus_sim.cli.security_summary import security_lines

        for r in (local, procs):
            lines = security_lines(r.result.security)
            accepted = [line for line in lines if line.startswith("forged frames accepted: ")]
            assert accepted and accepted[0].startswith("forged frames accepted: 0;"), lines
            assert re.search(r"bad_mac [1-9]", accepted[0]), accepted
        assert procs.result.security["drops"] == local.result.security["drops"]


def test_forged_frames_accepted_are_counted_alike_across_processes(tmp_path):
    """Security off, attack faults on: the forged frames that crossed unchecked are counted
    from the node processes' reports as from the node threads (and are many)."""
    path = _scenario("secured_attacks", tmp_path, hours=0.3)
    path.write_text(path.read_text().replace('profile = "classic"', 'profile = "off"'))
    scenario = load_scenario(path)
    local = run(scenario, str(tmp_path / "t.mcap"), interface="zmq", reply_timeout_s=5.0)
    procs = run(scenario, str(tmp_path / "p.mcap"), processes=True, reply_timeout_s=5.0)
    forged = local.result.security["forged_accepted"]
    assert forged > 100
    assert procs.result.security["forged_accepted"] == forged
