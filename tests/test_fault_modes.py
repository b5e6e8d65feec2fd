"""Every fault kind applies in every mode, through the bus layer (bus_sim/core/faultbus.py):
in-process real time, ``bess-hil node`` processes in lockstep (which log exactly what an
in-process lockstep run logs), and a fault acts where it says."""

from __future__ import annotations

import re
from collections import Counter

import can
import pytest

from bus_sim.core.faultbus import FaultBus, NodeFaultLayer, nmt_reset
from bus_sim.core.realtime import RealtimeOptions
from bus_sim.logs.log_trace import load_run
from bus_sim.mcaplog import iter_json
from bus_sim.runners import run_in_loop, run_inprocess, run_processes, run_realtime_inprocess
from dbc.codec import get_codec
from hil_scenarios import shipped
from hil_scenarios.loader import loads_scenario

# wall-clock timing (real time, node processes): run alone, not beside other tests
pytestmark = pytest.mark.wallclock

# Case 1 for 0.2 h (10 s ticks: tick k at k / 360 h), every kind in a window of its own
ALL_KINDS = "".join(
    f"[[faults]]\n{row}\n"
    for row in (
        'kind = "reboot"\nnode = 3\nt_h = 0.03',
        'kind = "stuck_estimate"\nnode = 1\nt_start_h = 0.01\nt_end_h = 0.04',
        'kind = "frozen_counter"\nnode = 2\nt_start_h = 0.05\nt_end_h = 0.07',
        'kind = "bad_crc"\nnode = 4\nt_start_h = 0.01\nt_end_h = 0.03',
        'kind = "corrupt"\nnode = 1\nt_start_h = 0.08\nt_end_h = 0.10\nbits = 2\nseed = 9',
        'kind = "wrong_dlc"\nnode = 2\nt_start_h = 0.09\nt_end_h = 0.11\ndlc = 0',
        'kind = "delay"\nnode = 4\nt_start_h = 0.11\nt_end_h = 0.14\nticks = 2',
        'kind = "frame_loss"\nt_start_h = 0.03\nt_end_h = 0.17\nrate = 0.2\nseed = 2',
        'kind = "babble"\nnode = 1\nt_start_h = 0.14\nt_end_h = 0.145\ncount = 5',
        'kind = "spoof"\nnode = 2\nas_node = 3\nt_start_h = 0.15\nt_end_h = 0.16',
        'kind = "node_loss"\nnode = 4\nt_h = 0.18',
    )
)
KINDS = set(re.findall(r'kind = "(\w+)"', ALL_KINDS))
BABBLE_TICKS = 2  # ticks 51 and 52 (0.14 h .. 0.145 h)


def _scenario(tmp_path, faults: str = ALL_KINDS, name: str = "modes"):
    text = re.sub(r"duration_h = [0-9.]+", "duration_h = 0.2", shipped("case1").read_text())
    path = tmp_path / f"{name}.toml"
    path.write_text(text + "\n" + faults)
    return loads_scenario(path.read_text(), source=str(path), name=name)


def _frames(path):
    return [
        (round(f.timestamp, 9), f.arbitration_id, bytes(f.data), f.is_rx)
        for f in load_run(str(path), keep_frames=True).frames
    ]


def _last_frame_s(path, node: int) -> float:
    codec = get_codec()
    ids = {codec.frame_id(k, node) for k in ("Est", "Cmd", "Heartbeat")}
    return max(
        f.timestamp for f in load_run(str(path), keep_frames=True).frames if f.arbitration_id in ids
    )


def test_every_kind_applies_in_real_time(tmp_path):
    scenario = _scenario(tmp_path)
    options = RealtimeOptions.make(scenario, cycle_ms=25.0)
    log = tmp_path / "rt.mcap"
    run = run_realtime_inprocess(scenario, str(log), options)
    r = run.result
    assert r.ticks == scenario.timing.n_ticks + 1
    faults = r.node_faults
    drops = Counter()
    for c in r.node_drops.values():
        drops.update(c)
    applied = Counter()
    for f in faults.values():
        applied.update({kind: n for (kind, _), n in f.applied.items()})
    assert faults[3].rebooted is not None and 10 <= faults[3].rebooted <= 13  # reboot
    for kind in ("stuck_estimate", "frozen_counter", "bad_crc", "corrupt", "wrong_dlc"):
        assert applied[kind] > 0, (kind, applied)
    assert drops["repeated_counter"] > 0 and drops["bad_crc"] > 0, drops
    assert drops["wrong_length"] > 0 and drops["sync_period"] > 0, drops  # wrong_dlc, babble
    assert sum(f.held for f in faults.values()) > 0  # delay
    assert sum(r.node_lost.values()) > 0 and r.meas_lost > 0  # frame_loss
    assert r.fault_frames["babble"] == 5 * BABBLE_TICKS and r.fault_frames["spoof"] > 0
    # node_loss: node 4 silent from its Sync at 0.18 h on (its timer may have fired once more)
    assert _last_frame_s(log, 4) < 0.18 * 3600 + 2 * scenario.timing.period_s
    logged = {e["kind"] for _, _, e in iter_json(str(log), "/sim/events")}
    assert KINDS <= logged


def test_node_processes_apply_every_kind_as_in_process(tmp_path):
    """A lockstep run with every fault kind: bess-hil node processes (each applying its own
    faults in its bus layer) log exactly the frames and truth of the in-process run."""
    pytest.importorskip("can_remote", reason="python-can-remote is not installed")
    scenario = _scenario(tmp_path)
    ref, procs = tmp_path / "inproc.mcap", tmp_path / "procs.mcap"
    local = run_in_loop(scenario, str(ref), reply_timeout_s=2.0)
    run = run_processes(scenario, str(procs), reply_timeout_s=3.0)
    assert local.timeouts == 0 and run.result.timeouts == 0
    assert run.lost == [] and run.early_exits == {}
    assert _frames(procs) == _frames(ref)
    truth = [[rec for _, _, rec in iter_json(str(p), "/sim/truth")] for p in (ref, procs)]
    assert truth[0] == truth[1]
    assert run.result.drops == local.drops and sum(local.drops.values()) > 0
    # each process reports what its layer did
    err = {n.node_id: n.stderr_text() for n in run.nodes}
    assert "rebooted=11" in err[3], err[3]
    assert "stuck_estimate/Est=" in err[1] and "corrupt/Est=" in err[1]
    assert "frozen_counter/Est=" in err[2] and "wrong_dlc/Est=" in err[2]
    assert "bad_crc/Est=" in err[4] and "blocked_rx=" in err[4]
    assert any(re.search(r"held=[1-9]", e) for e in err.values())


class _DropOne(NodeFaultLayer):
    """Node 1's bus loses node 2's Est frame of tick 20, and nothing else."""

    def __init__(self, scenario, node_id):
        super().__init__(scenario, node_id)
        self.est2 = get_codec().frame_id("Est", 2)
        self.dropped = 0

    def rx(self, msg):
        if self.node_id == 1 and msg.arbitration_id == self.est2 and self.tick == 20:
            self.dropped += 1
            return []
        return super().rx(msg)


def test_one_est_dropped_at_one_receiver_changes_only_that_nodes_next_state(tmp_path):
    scenario = _scenario(tmp_path, faults="", name="plain")
    codec = get_codec()
    logs = [tmp_path / "base.mcap", tmp_path / "drop.mcap"]
    run_inprocess(scenario, str(logs[0]))
    run = run_inprocess(scenario, str(logs[1]), node_layer=_DropOne)
    assert run.result.timeouts == 0

    def est(path):
        out = {}
        for f in load_run(str(path), keep_frames=True).frames:
            parsed = codec.parse_id(f.arbitration_id)
            if parsed and parsed[0] == "Est":
                out[(parsed[1], round(f.timestamp / scenario.timing.period_s))] = bytes(f.data)
        return out

    base, drop = est(logs[0]), est(logs[1])
    changed = sorted(key for key in base if base[key] != drop.get(key))
    assert changed, "the lost frame changed nothing"
    first = changed[0][1]
    assert first == 21  # the first tick that integrates over tick 20's estimates
    assert [key for key in changed if key[1] == first] == [(1, 21)]


def test_fault_bus_hands_the_node_an_nmt_reset_and_the_node_obeys():
    from bms_node.node import BmsNode, NodeConfig

    text = shipped("case1").read_text() + '\n[[faults]]\nkind = "reboot"\nnode = 2\nt_h = 1.0\n'
    scenario = loads_scenario(text, source=str(shipped("case1")), name="nmt")
    codec = get_codec()
    layer = NodeFaultLayer(scenario, 2)
    node = BmsNode(NodeConfig.from_scenario(scenario, 2))
    k0 = 360  # 1 h at 10 s ticks
    layer.tick = layer.view.last_tick = k0 - 1
    layer.view.measured = True
    meas = codec.encode("Meas", 2, {"SoC": 0.5, "Load": 0.05}, counter=k0)
    out = layer.rx(meas)
    assert [m.arbitration_id for m in out] == [0x000, meas.arbitration_id]
    assert bytes(out[0].data) == bytes([0x81, 2]) == bytes(nmt_reset(2).data)
    node.on_frame(codec.encode("Meas", 2, {"SoC": 0.5, "Load": 0.05}, counter=1))
    node.z_power = 0.3
    node.on_frame(out[0])
    assert node.z_power == 0.0 and node.soc is None  # reset: boot state
    node.z_power = 0.3
    node.on_frame(nmt_reset(3))  # another node's reset is not ours
    assert node.z_power == 0.3


def test_a_fault_bus_without_faults_passes_frames_and_closes_its_bus():
    inner = can.Bus(interface="virtual", channel="fb-plain")
    peer = can.Bus(interface="virtual", channel="fb-plain")
    bus = FaultBus(inner)
    try:
        msg = can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False)
        peer.send(msg)
        got = bus.recv(1.0)
        assert got is not None and got.arbitration_id == 0x123 and bytes(got.data) == b"\x01\x02"
        bus.send(msg)
        back = peer.recv(1.0)
        assert back is not None and back.arbitration_id == 0x123
    finally:
        bus.shutdown()
        peer.shutdown()
    assert inner._is_shutdown


def test_node_processes_in_real_time_apply_every_kind(tmp_path):
    pytest.importorskip("can_remote", reason="python-can-remote is not installed")
    scenario = _scenario(tmp_path)
    options = RealtimeOptions.make(scenario, cycle_ms=50.0)
    log = tmp_path / "rtprocs.mcap"
    run = run_processes(scenario, str(log), realtime=options)
    r = run.result
    assert r.ticks == scenario.timing.n_ticks + 1 and run.early_exits == {}
    err = {n.node_id: n.stderr_text() for n in run.nodes}
    assert re.search(r"rebooted=1[0-3]\b", err[3]), err[3]
    assert "stuck_estimate/Est=" in err[1] and "corrupt/Est=" in err[1], err[1]
    assert "frozen_counter/Est=" in err[2] and "wrong_dlc/Est=" in err[2], err[2]
    assert "bad_crc/Est=" in err[4] and "blocked_rx=" in err[4], err[4]
    assert any(re.search(r"held=[1-9]", e) for e in err.values())  # delay
    assert any(re.search(r"rx_lost=[1-9]", e) for e in err.values()) and r.meas_lost > 0
    # the simulator's checker saw the bad frames on the wire
    assert r.drops["bad_crc"] > 0 and r.drops["wrong_length"] > 0, r.drops
    assert r.fault_frames["babble"] == 5 * BABBLE_TICKS and r.fault_frames["spoof"] > 0
    assert _last_frame_s(log, 4) < 0.18 * 3600 + 2 * scenario.timing.period_s
    assert all(rec.timer is not None for rec in run.realtime.nodes.values())


def test_any_python_can_bus_plugs_in_one_per_node_and_one_for_the_simulator(tmp_path):
    scenario = _scenario(tmp_path, faults="", name="plug")
    opened: list = []

    def factory(who):
        bus = can.Bus(interface="virtual", channel="plug-in", receive_own_messages=False)
        opened.append((who, bus))
        return bus

    logs = [tmp_path / "default.mcap", tmp_path / "factory.mcap"]
    run_inprocess(scenario, str(logs[0]), channel="plug-in")
    run = run_inprocess(scenario, str(logs[1]), channel="plug-in", bus_factory=factory)
    assert [who for who, _ in opened] == [None, *scenario.node_ids]
    assert len({id(bus) for _, bus in opened}) == len(opened)  # never shared
    assert all(bus._is_shutdown for _, bus in opened)
    assert run.result.timeouts == 0 and _frames(logs[1]) == _frames(logs[0])
