"""Faults applied by the bus simulator on Case 1 (issue 7): random frame loss, garbage frames."""

from __future__ import annotations

from pathlib import Path

import can
import numpy as np

from bus_sim.analysis.metrics import compute
from bus_sim.logs.log_trace import load_run
from bus_sim.mcaplog import iter_json
from bus_sim.runners import run_in_loop
from dbc.codec import get_codec
from dbc.errors import DecodeError
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario


def _case1_with(tmp_path: Path, fault: str) -> Path:
    path = tmp_path / "case1_fault.toml"
    path.write_text(Path(shipped("case1")).read_text() + "\n[[faults]]\n" + fault)
    return path


def test_random_frame_loss_5_percent_holds_the_funnel(tmp_path):
    # 5 % of the Meas frames the simulator sends and 5 % of every frame each node listens to
    # (Sync excepted, see bus_sim.faults.kinds) are lost from t = 0.01 h (after the first tick).
    # Measured with seed 7: 702 Meas frames not sent, 504..554 receptions lost per node, funnel
    # held, err_power 3.6e-4 (bound 5e-3), err_soc 2.2e-3 (bound 5e-3).
    scenario = load_scenario(
        _case1_with(tmp_path, 'kind = "frame_loss"\nt_start_h = 0.01\nrate = 0.05\nseed = 7\n')
    )
    log = tmp_path / "loss.mcap"
    result = run_in_loop(scenario, str(log), reply_timeout_s=1.0)
    assert result.timeouts == 0
    n_meas = scenario.n * (scenario.timing.n_ticks + 1)
    assert 0.04 * n_meas < result.meas_lost < 0.06 * n_meas
    assert all(lost > 300 for lost in result.node_lost.values())
    logged = load_run(str(log))
    m = compute(logged.trace, logged.scenario)
    assert m.funnel_held and m.violations == 0
    assert all(m.within_bounds.values()), m.within_bounds
    events = [rec for _, _, rec in iter_json(str(log), "/sim/events")]
    assert [(e["kind"], e["detail"]["phase"], e["detail"]["rate"]) for e in events] == [
        ("frame_loss", "start", 0.05)
    ]


N_GARBAGE = 20_000


def _garbage_schedule(n_ticks: int, seed: int = 11) -> dict[int, list[can.Message]]:
    """N_GARBAGE random frames: ids 0x080..0x77F, DLC 0..8, random data, spread over ticks."""
    rng = np.random.default_rng(seed)
    ticks = np.sort(rng.integers(1, n_ticks + 1, N_GARBAGE))
    ids = rng.integers(0x080, 0x780, N_GARBAGE)
    dlcs = rng.integers(0, 9, N_GARBAGE)
    data = rng.integers(0, 256, (N_GARBAGE, 8), dtype=np.uint8)
    out: dict[int, list[can.Message]] = {}
    for k, fid, dlc, row in zip(ticks, ids, dlcs, data):
        out.setdefault(int(k), []).append(
            can.Message(arbitration_id=int(fid), data=bytes(row[:dlc]), is_extended_id=False)
        )
    return out


def test_garbage_frames_are_dropped_and_case1_holds(tmp_path):
    scenario = load_scenario(shipped("case1"))
    schedule = _garbage_schedule(scenario.timing.n_ticks)
    codec = get_codec()
    # the frames each node listens to (and so checks): Sync, its Meas, its neighbours' Est
    wanted = {
        nid: {codec.frame_id("Sync"), codec.frame_id("Meas", nid)}
        | {codec.frame_id("Est", j) for j in scenario.neighbours(nid)}
        for nid in scenario.node_ids
    }
    garbage = [m for frames in schedule.values() for m in frames]
    reaching = {nid: sum(m.arbitration_id in ids for m in garbage) for nid, ids in wanted.items()}
    # Residual: a garbage frame is accepted only if it is 8 bytes on a listened id, not Sync
    # (whose sequence rule passes a random tick with probability 16 / 2**32), its CRC-8 matches
    # (1/256) and its alive counter is 1..3 ahead (3/16): about 7.3e-4 per such frame.
    sync_id = codec.frame_id("Sync")
    exposed = sum(
        len(m.data) == 8 and m.arbitration_id != sync_id and m.arbitration_id in wanted[nid]
        for m in garbage
        for nid in wanted
    )
    residual = exposed / 256 * 3 / 16
    assert residual < 0.1  # expected accepted garbage frames in this run, all nodes together

    log = tmp_path / "garbage.mcap"
    result = run_in_loop(scenario, str(log), inject=lambda k: schedule.get(k, []))
    assert result.injected == N_GARBAGE and result.timeouts == 0
    # The simulator checks every frame it sends. A garbage frame passes the decoder only when
    # it is 8 bytes on one of the DBC's ids with a matching CRC-8 (1/256; Sync: in sequence);
    # such a frame on a sender it has not heard before (node-IDs 5..127) passes the counter
    # check as that sender's first frame. Expected: 1/256 of the 8-byte garbage on DBC ids.
    decodable = []
    for m in garbage:
        if m.arbitration_id == sync_id:
            continue  # not the simulator's Sync: counted as foreign, never a tick
        try:
            decodable.append(codec.decode(m))
        except DecodeError:
            pass
    dbc_ids = [m for m in garbage if len(m.data) == 8 and codec.parse_id(m.arbitration_id)]
    # the CiA 301 heartbeat has no CRC: a 1-byte frame on 0x701..0x77F decodes when its byte
    # is one of the 4 NMT states (4/256; any other byte is dropped as bad_value)
    beats = [
        m
        for m in garbage
        if len(m.data) == 1 and (codec.parse_id(m.arbitration_id) or ("",))[0] == "Heartbeat"
    ]
    expected = len(dbc_ids) / 256 + 4 * len(beats) / 256
    assert len(decodable) <= 3 * expected + 3, (len(decodable), expected)
    # none of them is on an id a node of the scenario listens to
    assert not any(d.frame_id in ids for d in decodable for ids in wanted.values())
    # a valid frame of a node-ID that is not in the scenario is dropped too (unknown_node)
    known = [d for d in decodable if d.node_id in scenario.node_ids]
    assert result.drops["unknown_node"] == len(decodable) - len(known)
    assert result.foreign_syncs == sum(m.arbitration_id == sync_id for m in garbage) > 0
    assert sum(result.drops.values()) + result.foreign_syncs == N_GARBAGE - len(known)
    assert set(result.drops) <= {
        "unknown_id", "wrong_length", "bad_crc", "bad_value", "unknown_node"
    }  # fmt: skip
    # every garbage frame that reached a node's checker is dropped there, by reason
    for nid in scenario.node_ids:
        assert sum(result.node_drops[nid].values()) == reaching[nid], (nid, result.node_drops)
    logged = load_run(str(log), keep_frames=True)
    assert sum(logged.drops.values()) == N_GARBAGE - len(known)
    # (lockstep determinism with garbage frames: tests/test_lockstep_golden.py's "garbage"
    # digest and tests/test_rerun.py's garbage rerun)
    m = compute(logged.trace, logged.scenario)
    assert m.funnel_held and m.violations == 0
    assert all(m.within_bounds.values()), m.within_bounds


def test_sync_sequence_rule():
    """dbc/syncrule.py: one step ahead is taken; a repeat, an older tick, another period
    and a jump not confirmed by the next Sync are dropped by reason."""
    codec = get_codec()
    rx = codec.checker(period_ms=10_000)

    def sync(tick, period=10_000):
        return codec.encode("Sync", None, {"Tick": tick, "PeriodMs": period})

    assert rx.receive(sync(100)) is not None  # the first Sync sets the reference
    assert rx.receive(sync(100)) is None  # repeated: never answered twice
    assert rx.receive(sync(101)) is not None
    assert rx.receive(sync(99)) is None  # behind
    assert rx.receive(sync(117)) is None  # a jump on its own word: not adopted
    assert rx.receive(sync(102)) is not None  # the real timeline goes on
    assert rx.receive(sync(103, period=5_000)) is None  # another period
    assert rx.receive(sync(120)) is None  # a jump ...
    assert rx.receive(sync(121)) is not None  # ... confirmed by the next Sync
    assert rx.receive(sync(122)) is not None
    assert rx.drops == {"sync_repeated": 1, "sync_behind": 1, "sync_ahead": 2, "sync_period": 1}
    rx.reset()
    assert rx.receive(sync(5)) is not None  # a reset (reboot) takes any tick
    assert rx.receive(sync(0xFFFFFFFF)) is None  # behind, modulo 2**32
    wrap = codec.checker()
    assert wrap.receive(sync(0xFFFFFFFF)) is not None
    assert wrap.receive(sync(0)) is not None  # the tick wraps at 2**32


def test_an_estimate_that_overtakes_the_sync_is_taken_after_it(tmp_path):
    """The virtual bus puts a Sync into the receivers' queues one after another, so a fast
    neighbour's Est(k) can reach a node before that node's own Sync(k). The node must answer
    the same either way (lockstep determinism): replay a logged run into a fresh node in the
    logged order and with every neighbour Est(k) moved before Sync(k)."""
    from bms_node.node import BmsNode, NodeConfig

    text = Path(shipped("case1")).read_text().replace("duration_h = 10.0", "duration_h = 0.5")
    path = tmp_path / "short.toml"
    path.write_text(text)
    scenario = load_scenario(path)
    log = tmp_path / "short.mcap"
    run_in_loop(scenario, str(log))
    frames = load_run(str(log), keep_frames=True).frames
    codec = get_codec()
    nid = 4
    est_ids = {codec.frame_id("Est", j) for j in scenario.neighbours(nid)}
    sync_id = codec.frame_id("Sync")

    def answers(order):
        node = BmsNode(NodeConfig.from_scenario(scenario, nid))
        return [
            (m.arbitration_id, bytes(m.data)) for f in order for m in node.on_frame(f)
        ], node.drops

    early: list = []
    pending_sync = None
    for f in frames:  # per tick: Meas, Sync, then the replies (Est first)
        if f.arbitration_id == sync_id:
            if pending_sync is not None:
                early.append(pending_sync)
            pending_sync = f
        elif f.arbitration_id in est_ids and pending_sync is not None:
            early.append(f)  # the Est of the tick moved before its Sync
        else:
            if pending_sync is not None and f.arbitration_id not in est_ids:
                early.append(pending_sync)
                pending_sync = None
            early.append(f)
    if pending_sync is not None:
        early.append(pending_sync)
    assert len(early) == len(frames)
    logged_order, drops1 = answers(frames)
    overtaken, drops2 = answers(early)
    assert early != frames and len(logged_order) > 2 * scenario.timing.n_ticks
    assert overtaken == logged_order and not drops1 and not drops2
