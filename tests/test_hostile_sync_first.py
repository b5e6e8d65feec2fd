"""A forged Sync before the first real one (dbc/syncrule.py: the first Sync is provisional).

Sync carries no CRC and no counter. The rule used to take the first Sync a receiver heard on its
own word: a forged Sync(5000) before the simulator's Sync(0) became every node's clock, and the
real Syncs 0, 1, 2, ... all looked behind it and were dropped (in lockstep the nodes answered no
tick of the run). Now the first Sync is adopted at once but provisionally: a tick behind it is a
candidate like a jump ahead, and two Syncs in a row that agree on another timeline replace it
(``SyncRule.restarted``; the node starts again there as at a first Sync). A forged first Sync
costs the real timeline one tick; a real first Sync is still answered in its own tick.
"""

from __future__ import annotations

import re
from collections import Counter

import can
import numpy as np
import pytest

from bms_node.group import NodeGroup
from bms_node.node import BmsNode, NodeConfig
from bms_node.realtime_agent import RealtimeAgent
from bus_sim.analysis.metrics import compute
from bus_sim.core.engine import plant_frames
from bus_sim.logs.log_trace import load_run
from bus_sim.runners import run_in_loop
from dbc.codec import get_codec
from dbc.syncrule import (
    SYNC_AHEAD,
    SYNC_BEHIND,
    SYNC_PERIOD,
    SYNC_REPEATED,
    TICK_MODULUS,
    SyncRule,
)
from hil_scenarios import shipped
from hil_scenarios.loader import loads_scenario

PERIOD = 10_000  # ms, Case 1
FORGED = 5000  # the forged first Sync's tick

CODEC = get_codec()


def _judge(rule: SyncRule, ticks, period=PERIOD):
    return [rule.judge(t, period) for t in ticks]


# ------------------------------------------------------------------------------ the rule
def test_a_real_first_sync_is_taken_at_once_and_confirmed_by_the_next():
    rule = SyncRule(PERIOD)
    assert rule.judge(0, PERIOD) is None  # answered in its own tick (lockstep)
    assert (rule.last, rule.confirmed, rule.restarted) == (0, False, False)
    assert rule.judge(1, PERIOD) is None
    assert (rule.last, rule.confirmed, rule.restarted) == (1, True, False)


def test_a_node_that_joins_a_run_under_way_is_taken_at_its_first_sync():
    rule = SyncRule(PERIOD)
    assert _judge(rule, [812, 813, 814]) == [None, None, None]
    assert rule.confirmed and not rule.restarted


def test_a_forged_first_sync_ahead_is_given_up_for_the_real_timeline():
    """Forged 5000, then the real 0, 1, 2: 0 is dropped (behind a provisional timeline: the
    candidate), 1 confirms it (a restart), 2 goes on; one real tick lost."""
    rule = SyncRule(PERIOD)
    assert _judge(rule, [FORGED, 0]) == [None, SYNC_BEHIND]
    assert rule.judge(1, PERIOD) is None
    assert (rule.last, rule.confirmed, rule.restarted) == (1, True, True)
    assert rule.judge(2, PERIOD) is None and not rule.restarted
    # confirmed now: a tick behind is dropped and no candidate, even two in a row
    assert _judge(rule, [0, 1, 2, FORGED + 1]) == [SYNC_BEHIND, SYNC_BEHIND, SYNC_REPEATED,
                                                   SYNC_AHEAD]  # fmt: skip
    assert rule.judge(3, PERIOD) is None and rule.last == 3


def test_a_forged_first_sync_behind_is_given_up_too():
    rule = SyncRule(PERIOD)
    assert _judge(rule, [3, 812, 813]) == [None, SYNC_AHEAD, None]
    assert rule.restarted and rule.last == 813


def test_a_forged_sync_after_the_real_first_one_costs_nothing():
    rule = SyncRule(PERIOD)
    assert _judge(rule, [0, FORGED, 1, 2]) == [None, SYNC_AHEAD, None, None]
    assert not rule.restarted and rule.confirmed
    rule = SyncRule(PERIOD)
    assert _judge(rule, [0, TICK_MODULUS - 7, 1]) == [None, SYNC_BEHIND, None]


def test_a_confirmed_jump_is_not_a_restart():
    rule = SyncRule(PERIOD)
    assert _judge(rule, [0, 1, 20, 21]) == [None, None, SYNC_AHEAD, None]
    assert rule.last == 21 and rule.confirmed and not rule.restarted


@pytest.mark.parametrize("forged", [1, 2, 3, 5])
def test_each_forged_sync_before_the_confirmation_costs_at_most_one_real_tick(forged):
    """``forged`` forged Syncs, one before each of the first real Syncs (none consecutive with
    another): the real timeline is taken at real tick ``forged``, the ticks before are lost."""
    rule = SyncRule(PERIOD)
    seq, real = [], []
    for i in range(forged + 3):
        if i < forged:
            seq.append((FORGED + 100 * i, False))
        seq.append((i, True))
    for tick, is_real in seq:
        if rule.judge(tick, PERIOD) is None and is_real:
            real.append(tick)
    assert real == list(range(forged, forged + 3))
    assert rule.confirmed and rule.last == forged + 2


def test_two_consecutive_forged_syncs_before_the_first_real_one_still_win():
    """The rule's stated limit: two forged Syncs in a row are a timeline like the real one."""
    rule = SyncRule(PERIOD)
    assert _judge(rule, [FORGED, FORGED + 1, 0, 1, 2]) == [None, None] + [SYNC_BEHIND] * 3


def test_the_first_syncs_period_is_provisional_when_the_receiver_does_not_know_it():
    rule = SyncRule()  # a log reader without the scenario's period (export --decoded)
    assert rule.judge(7, 5_000) is None
    assert _judge(rule, [0, 1]) == [SYNC_PERIOD, None]
    assert (rule.period_ms, rule.last, rule.restarted) == (PERIOD, 1, True)
    assert rule.judge(2, 5_000) == SYNC_PERIOD  # confirmed: another period is dropped
    known = SyncRule(PERIOD)  # a node knows its scenario's period: never a candidate
    assert known.judge(7, 5_000) == SYNC_PERIOD and known.last is None


def test_a_reset_makes_the_next_sync_provisional_again():
    rule = SyncRule(PERIOD)
    assert _judge(rule, [0, 1, 2]) == [None] * 3
    rule.reset()
    assert _judge(rule, [FORGED, 3, 4]) == [None, SYNC_BEHIND, None]
    assert rule.restarted


# ------------------------------------------------------------------------------ a node
def _scenario(duration_h: float):
    text = re.sub(
        r"duration_h = [0-9.]+", f"duration_h = {duration_h}", shipped("case1").read_text()
    )
    return loads_scenario(text, source=str(shipped("case1")), name="case1_forged_first")


def _sync(tick: int) -> can.Message:
    return CODEC.encode("Sync", None, {"Tick": tick % TICK_MODULUS, "PeriodMs": PERIOD})


def _cmd_counters(frames) -> list[int]:
    cmd = CODEC.frame_id("Cmd", 2)
    return [m.data[1] & 0xF for m in frames if m.arbitration_id == cmd]


def _est_cmd(frames) -> list[tuple[int, bytes]]:
    keep = {CODEC.frame_id("Est", 2), CODEC.frame_id("Cmd", 2)}
    return [(m.arbitration_id, bytes(m.data)) for m in frames if m.arbitration_id in keep]


def test_a_node_answers_the_forged_first_sync_once_then_every_real_tick_from_the_second():
    """Node 2 alone, the forged Sync after Meas(0) (so the node can answer it): one answer to
    the forged tick, none to Sync(0), one per real tick from 1 on; the node then answers as a
    node whose first Sync was Sync(1) (nothing integrated over the dropped timeline's gap; its
    Diag counts the dropped Sync)."""
    sc = _scenario(0.1)
    node = BmsNode(NodeConfig.from_scenario(sc, 2))
    joined = BmsNode(NodeConfig.from_scenario(sc, 2))  # a node that first hears Sync(1)

    def meas(k):
        return CODEC.encode("Meas", 2, {"SoC": 0.6 - 0.001 * k, "Load": 0.05}, counter=k)

    node.on_frame(meas(0))
    assert _cmd_counters(node.on_frame(_sync(FORGED))) == [FORGED & 0xF]
    assert node.on_frame(_sync(0)) == []
    for k in range(1, 20):
        node.on_frame(meas(k))
        joined.on_frame(meas(k))
        got, want = node.on_frame(_sync(k)), joined.on_frame(_sync(k))
        assert _cmd_counters(got) == [k & 0xF]
        # Est and Cmd byte for byte (Diag differs by the one dropped Sync it counts)
        assert _est_cmd(got) == _est_cmd(want), k
    assert node.last_tick == 19 and node.drops == {SYNC_BEHIND: 1}


def test_a_first_real_sync_is_answered_in_its_tick():
    sc = _scenario(0.1)
    node = BmsNode(NodeConfig.from_scenario(sc, 2))
    node.on_frame(CODEC.encode("Meas", 2, {"SoC": 0.6, "Load": 0.05}, counter=0))
    assert _cmd_counters(node.on_frame(_sync(0))) == [0]


def test_a_group_on_a_closed_loop_rejoins_the_real_clock_after_one_tick():
    """Case 1's four nodes as a NodeGroup and as separate BmsNodes (byte for byte the same
    answers), closed loop (each Est to its neighbours, each Cmd to the plant), the forged
    Sync(5000) between Meas(0) and Sync(0): every node answers the forged tick once, no node
    answers tick 0, all four answer every tick from 1 on, with the tick's alive counter."""
    sc = _scenario(0.1)
    ids = sc.node_ids
    singles = {nid: BmsNode(NodeConfig.from_scenario(sc, nid)) for nid in ids}
    group = NodeGroup.from_scenario(sc)
    soc = np.array([n.soc0 for n in sc.nodes])
    load = np.array([0.05, 0.06, 0.04, 0.05])
    cmd_ids = {CODEC.frame_id("Cmd", nid) for nid in ids}
    answered: Counter[int] = Counter()  # tick -> Cmd frames with the tick's alive counter
    forged_answers = 0

    def both(msg):
        a = {}
        for nid, node in singles.items():
            if node.wants(msg.arbitration_id):
                out = node.on_frame(msg)
                if out:
                    a[nid] = out
        b = group.deliver(msg)
        assert {n: [bytes(m.data) for m in f] for n, f in a.items()} == {
            n: [bytes(m.data) for m in f] for n, f in b.items()
        }
        return sorted((m for f in a.values() for m in f), key=lambda m: m.arbitration_id)

    alive = np.ones(len(ids), dtype=bool)
    for k in range(sc.timing.n_ticks + 1):
        frames = plant_frames(CODEC, ids, soc, load, alive, k, PERIOD)
        for msg in frames[:-1]:
            both(msg)
        replies = []
        if k == 0:
            replies += both(_sync(FORGED))
            forged_answers = sum(m.arbitration_id in cmd_ids for m in replies)
        replies += both(frames[-1])
        for msg in replies:
            both(msg)  # Est to the neighbours
            if msg.arbitration_id in cmd_ids and (msg.data[1] & 0xF) == k & 0xF and k:
                answered[k] += 1
        soc = soc - 0.001
    assert forged_answers == len(ids)
    n_ticks = sc.timing.n_ticks + 1
    assert answered == {k: len(ids) for k in range(1, n_ticks)}
    for nid in ids:
        assert singles[nid].last_tick == n_ticks - 1
        assert singles[nid].drops[SYNC_BEHIND] == 1
        assert singles[nid].violations == group.nodes[nid].violations == []


# ------------------------------------------------------------------------------ a run
def _cmd_per_tick(path, sc) -> tuple[Counter, Counter]:
    """From the log: per tick, the Cmd frames of the nodes, and those with the tick's counter."""
    cmd_ids = {CODEC.frame_id("Cmd", nid) for nid in sc.node_ids}
    every, genuine = Counter(), Counter()
    for m in load_run(str(path), keep_frames=True).frames:
        if m.is_rx and m.arbitration_id in cmd_ids:
            k = int(m.timestamp / sc.timing.period_s + 1e-9)
            every[k] += 1
            genuine[k] += (m.data[1] & 0xF) == k & 0xF
    return every, genuine


def test_lockstep_run_with_a_forged_sync_before_the_first_real_one(tmp_path):
    """Case 1 for 0.05 h (19 ticks), the engine's inject hook puts a Sync(5000) on the bus
    before tick 0's frames (before Meas(0): the nodes, measuring nothing yet, do not answer
    it). Before the rule confirmed the first Sync: no Cmd in any tick (every real Sync behind
    5000), 19 reply timeouts per node, no complete tick in the log. Now: tick 0 unanswered
    (its Sync is the candidate), every node's Cmd in each of the 18 ticks 1..18, the funnel
    held."""
    sc = _scenario(0.05)
    forged = _sync(FORGED)
    path = tmp_path / "forged_first.mcap"
    result = run_in_loop(
        sc, str(path), reply_timeout_s=0.5, inject=lambda k: [forged] if k == 0 else []
    )
    n_ticks = sc.timing.n_ticks + 1
    every, genuine = _cmd_per_tick(path, sc)
    answered = [k for k in range(n_ticks) if genuine[k] == sc.n]
    assert answered == list(range(1, n_ticks)), (dict(every), dict(genuine))
    assert every[0] == 0 and result.timeouts == sc.n  # tick 0 only
    assert result.frame_counts["Cmd"] == sc.n * (n_ticks - 1)
    assert result.injected == result.foreign_syncs == 1
    for nid in sc.node_ids:
        assert result.node_drops[nid] == {SYNC_BEHIND: 1}, result.node_drops[nid]
    run = load_run(str(path))
    assert len(run.trace.t) == n_ticks - 1
    m = compute(run.trace, run.scenario)
    assert m.funnel_held and m.violations == 0
    # the log's reader drops the given-up tick 5000 and ends at the run's last tick
    assert run.last_sync_tick == n_ticks - 1 and 5000 * sc.timing.period_h not in run.trace.t
    from bus_sim.analysis.outcome import evaluate_log

    outcome = evaluate_log(str(path))
    assert outcome.reached_ticks == n_ticks and outcome.incomplete is None
    # tick 0 was owed and not answered: the verdict says so
    assert any("no Cmd in 1 of" in what for _, what in outcome.node_problems), outcome.verdict()


# ------------------------------------------------------------------------------ real time
def test_a_realtime_node_restarts_its_epoch_and_timer_on_the_real_timeline():
    """RealtimeAgent learns its epoch from the Syncs (the earliest estimate wins): the forged
    first Sync's epoch is 5000 ticks early; when the rule gives it up the epoch is learnt anew
    from the Sync that replaced it, the node's clock starts again and the timer restarts."""
    sc = _scenario(0.1)
    node = BmsNode(NodeConfig.from_scenario(sc, 2))
    bus = can.Bus(interface="virtual", channel="test_hostile_sync_first_rt")
    try:
        agent = RealtimeAgent(node, bus, cycle_s=0.1, time_scale=100.0)
        tick_wall = PERIOD / 1e3 / 100.0
        agent._on_sync(_sync(FORGED), 100.0)
        assert agent.epoch == pytest.approx(100.0 - FORGED * tick_wall)
        node.last_tick = FORGED  # the timer stepped the forged tick
        agent._on_sync(_sync(0), 100.05)  # the candidate: dropped, the epoch unchanged
        assert agent.epoch == pytest.approx(100.0 - FORGED * tick_wall) and not agent._restart
        agent._on_sync(_sync(1), 100.15)
        assert agent.epoch == pytest.approx(100.15 - tick_wall)
        assert agent._restart and node.last_tick is None
        agent._on_sync(_sync(2), 100.24)  # a later Sync refines the epoch as before
        assert agent.epoch == pytest.approx(100.24 - 2 * tick_wall)
    finally:
        bus.shutdown()
