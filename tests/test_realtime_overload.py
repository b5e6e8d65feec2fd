"""Real time under overload: deadline misses counted by the node, shown per node, and one
"overloaded" verdict entry (instead of a list of losses) that fails ``--check``.

The node's count is made without a timing race: its clock is put far before or after the
deadline. The verdict is judged from a short in-process real-time run whose report is then
given known figures.
"""

from __future__ import annotations

import time

import can
import pytest
from scenario_files import shortened

from bms_node.node import BmsNode, NodeConfig
from bms_node.realtime_agent import RealtimeAgent, TimerStats
from bus_sim.analysis.outcome import Loss, Outcome, evaluate_log
from bus_sim.cli.summary import outcome_lines, realtime_lines
from bus_sim.core.realtime import NodeRealtime, RealtimeOptions, RealtimeReport
from bus_sim.runners import run_realtime_inprocess
from dbc.codec import get_codec
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario


def test_timer_stats_count_late_answers_and_skipped_ticks_as_deadline_misses():
    stats = TimerStats(0.01, steps=100, skipped=2, late_answers=3, worst_late_s=0.0042)
    assert stats.deadline_misses == 5
    d = stats.as_dict()
    assert (d["deadline_misses"], d["late_answers"], d["skipped"]) == (5, 3, 2)
    assert d["worst_late_ms"] == pytest.approx(4.2)
    assert "5 deadline misses (3 answers after the next Sync was due, worst 4.20 ms late; " \
        "2 ticks skipped)" in stats.line()  # fmt: skip


@pytest.mark.parametrize(("epoch_offset_s", "late"), [(-10.0, 1), (10.0, 0)])
def test_a_node_counts_an_answer_sent_after_its_deadline(epoch_offset_s, late):
    scenario = load_scenario(shipped("case1"))
    node = BmsNode(NodeConfig.from_scenario(scenario, 1))
    codec = get_codec()
    node.on_frame(codec.encode("Meas", 1, {"SoC": 0.8, "Load": 0.06}, counter=5))
    bus = can.Bus(interface="virtual", channel="overload-test", receive_own_messages=False)
    try:
        agent = RealtimeAgent(node, bus, cycle_s=0.01, time_scale=1000.0, phase=0.5)
        agent._period_ms = 10_000.0
        # tick 5's deadline (the next Sync) is epoch + 60 ms: long past, or 10 s ahead
        agent.epoch = time.monotonic() + epoch_offset_s
        agent._fire(5)
    finally:
        bus.shutdown()
    assert node.last_tick == 5 and agent.stats.steps == 1
    assert agent.stats.late_answers == late and agent.stats.deadline_misses == late


def _report(misses: dict[int, int], sim_late: int = 0) -> RealtimeReport:
    nodes = {}
    for nid, n in misses.items():
        rec = NodeRealtime(nid, on_time=10)
        rec.timer = {"jitter_ms": {"p50": 0.1, "p99": 0.2, "max": 0.3}, "skipped": 0,
                     "deadline_misses": n}  # fmt: skip
        nodes[nid] = rec
    return RealtimeReport(0.01, 1000.0, nodes, sim_late=sim_late, silence_ticks=3)


def test_the_report_states_the_silence_threshold_and_the_deadline_misses():
    report = _report({1: 0, 2: 7})
    assert report.silence_line().startswith("silence threshold: 3 ticks = 30 ms wall")
    assert "silence threshold: 3 ticks = 30 ms" in report.format()
    assert report.format().splitlines()[-1].split()[-2] == "7"  # node 2's deadline misses
    assert report.overload() == {1: 0, 2: 7}
    assert _report({1: 0, 2: 0}).overload() is None
    assert _report({1: 0}, sim_late=2).overload() == {1: 0}
    big = _report({nid: nid % 3 for nid in range(1, 21)})
    text = realtime_lines(big)
    assert "silence threshold: 3 ticks = 30 ms" in text
    assert "deadline misses (late answers + ticks skipped): min 0 (node 3)" in text


@pytest.mark.wallclock  # a real-time run (its figures are then set: the verdict is not timed)
def test_an_overloaded_run_gets_one_verdict_line_and_fails_check(tmp_path):
    scenario = load_scenario(shortened("case1", tmp_path, 0.05))
    log = tmp_path / "rt.mcap"
    run = run_realtime_inprocess(scenario, str(log), RealtimeOptions.make(scenario, cycle_ms=10))
    report = run.realtime
    report.sim_late = 0
    for rec in report.nodes.values():
        rec.timer = dict(rec.timer, deadline_misses=0)
    calm = evaluate_log(str(log), run)
    assert calm.overload is None and not any("overloaded" in f for f in calm.failed)
    report.nodes[2].timer["deadline_misses"] = 9
    report.sim_late = 1
    loaded = evaluate_log(str(log), run)
    assert loaded.overload == {1: 0, 2: 9, 3: 0, 4: 0}
    entries = [f for f in loaded.failed if "overloaded" in f]
    assert entries == [
        "overloaded (deadline misses per node 1: 0, 2: 9, 3: 0, 4: 0; simulator 1 firings late)"
    ]
    assert loaded.exit_code(check=True) == 1 and loaded.exit_code(check=False) == 0
    assert loaded.as_json()["overload"]["deadline_misses"] == {"1": 0, "2": 9, "3": 0, "4": 0}


def test_losses_while_overloaded_are_one_line_not_one_each():
    out = Outcome("x", [1, 2, 3], 100, 100, None)
    out.losses = [Loss(n, False, t, t * 0.01, t + 3, t + 5) for n, t in ((1, 10), (1, 40), (3, 50))]
    out.losses.append(Loss(2, True, 60, 0.6))
    lines = outcome_lines(out)
    assert sum(line.startswith("loss: ") for line in lines) == 4
    out.overload = {1: 30, 2: 0, 3: 12}
    lines = outcome_lines(out)
    assert [line for line in lines if line.startswith("loss")] == [
        "loss: node 2: scripted node_loss at t = 0.6000 h (tick 60)",
        "losses while overloaded: 3 detected (not scripted) at nodes 1, 3, 3 rejoined",
    ]


def test_the_overload_entry_replaces_the_losses_it_caused():
    from bus_sim.analysis.outcome import _judge_overload

    out = Outcome("x", [1, 2, 3], 100, 100, None)
    out.node_problems = [(1, "lost (not scripted) at tick 10"), (3, "no Cmd accepted")]
    _judge_overload(out, _report({1: 30, 2: 0, 3: 12}), [])
    assert out.failed == [
        "node 3: no Cmd accepted",
        "overloaded (deadline misses per node 1: 30, 2: 0, 3: 12)",
    ]
    many = Outcome("y", list(range(1, 21)), 100, 100, None)
    _judge_overload(many, _report({nid: 2 * (nid > 15) for nid in range(1, 21)}), [])
    assert many.failed == [
        "overloaded (10 deadline misses at 5 of 20 nodes (16-20), most 2 at node 16)"
    ]


def test_a_few_misses_of_a_long_run_are_jitter_not_an_overload():
    """Above OVERLOAD_SHARE (1 %) of a node's ticks, or of the simulator's firings, only."""
    from bus_sim.core.realtime import OVERLOAD_SHARE

    def report(misses: int, sim_late: int = 0) -> RealtimeReport:
        rep = _report({1: misses}, sim_late=sim_late)
        rep.nodes[1].on_time = 1000
        rep.sim_intervals = [0.01] * 999  # 1000 firings
        return rep

    assert OVERLOAD_SHARE == 0.01
    assert report(10).overload() is None and report(0, sim_late=10).overload() is None
    assert report(11).overload() == {1: 11}
    assert report(0, sim_late=11).overload() == {1: 0}


def test_a_log_alone_is_judged_overloaded_as_the_run_was():
    """The runners log the overload (``realtime_overload``): ``report`` of the log alone gives
    the run's verdict entry; a calm run logs nothing."""
    from bus_sim.analysis.outcome import _judge_overload

    class Log:
        def __init__(self):
            self.events = []

        def event(self, t_h, kind, node, **detail):
            self.events.append({"t_h": t_h, "kind": kind, "node": node, "detail": detail})

    loaded, calm = Log(), Log()
    _report({1: 30, 2: 0}, sim_late=4).log_overload(loaded, 0.3)
    _report({1: 0, 2: 0}).log_overload(calm, 0.3)
    assert [e["kind"] for e in loaded.events] == ["realtime_overload"] and calm.events == []
    out = Outcome("x", [1, 2], 100, 100, None)
    _judge_overload(out, None, loaded.events)
    assert out.overload == {1: 30, 2: 0} and out.overload_sim_late == 4
    assert out.failed == [
        "overloaded (deadline misses per node 1: 30, 2: 0; simulator 4 firings late)"
    ]
    quiet = Outcome("y", [1, 2], 100, 100, None)
    _judge_overload(quiet, None, calm.events)
    assert quiet.overload is None and quiet.failed == []
