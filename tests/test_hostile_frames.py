"""Every received frame is checked before use (issue 13): hostile frames injected into a short
Case 1 run (bus_sim/faults/hostile.py) are dropped and counted by reason, never end the run, never
make a node answer a Sync twice, and leave every estimate, set-point and SoC bit for bit as in
the clean run."""

from __future__ import annotations

import re

import numpy as np
import pytest

from bus_sim.cli.summary import guard_lines
from bus_sim.faults import hostile
from bus_sim.logs.log_trace import load_run
from bus_sim.mcaplog import iter_json
from bus_sim.runners import run_in_loop
from hil_scenarios import shipped
from hil_scenarios.loader import loads_scenario

DURATION_H = 0.25  # 91 ticks
START = 10  # first tick of the attacks


def _scenario(duration_h: float = DURATION_H):
    text = re.sub(
        r"duration_h = [0-9.]+", f"duration_h = {duration_h}", shipped("case1").read_text()
    )
    return loads_scenario(text, source=str(shipped("case1")), name="case1_hostile")


def _run(tmp_path, kind: str | None):
    sc = _scenario()
    path = tmp_path / f"{kind or 'clean'}.mcap"
    inject = None if kind is None else hostile.make(kind, sc, seed=3, start=START)
    result = run_in_loop(sc, str(path), reply_timeout_s=2.0, inject=inject)
    return sc, path, result


def _arrays(path):
    tr = load_run(str(path)).trace
    truth = [rec for _, _, rec in iter_json(str(path), "/sim/truth")]
    return {
        "phat": tr.phat,
        "ehat": tr.ehat,
        "cmd": tr.power,
        "soc": np.array([r["soc"] for r in truth]),
        "power": np.array([r["power"] for r in truth]),
    }


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    sc, path, result = _run(tmp_path_factory.mktemp("clean"), None)
    return result, _arrays(path)


#: kind -> (the nodes' drop reason, frames per attacked tick; None: a single frame)
SYNC_KINDS = {
    "sync_ahead": ("sync_ahead", None),
    "sync_ahead_each": ("sync_ahead", 1),
    "sync_repeated": ("sync_repeated", 19),
    "sync_behind": ("sync_behind", 1),
    "sync_period": ("sync_period", 1),
}


@pytest.mark.parametrize("kind", list(SYNC_KINDS))
def test_forged_syncs_are_dropped_counted_and_change_nothing(tmp_path, clean, kind):
    """A Sync 16 ticks ahead (once, or every tick), 19 copies of each Sync, a Sync behind or of
    another period: every node drops each one by reason, answers every real Sync once (as many
    Cmd frames as the clean run) and computes exactly what it computes without them; the
    simulator counts each as a Sync it did not send and logs it as an event."""
    clean_result, clean_arrays = clean
    sc, path, result = _run(tmp_path, kind)
    reason, per_tick = SYNC_KINDS[kind]
    attacked = 1 if per_tick is None else per_tick * (sc.timing.n_ticks + 1 - START)
    assert result.injected == attacked
    assert result.timeouts == 0 and not result.interrupted
    assert result.frame_counts["Cmd"] == clean_result.frame_counts["Cmd"]
    for nid in sc.node_ids:
        assert result.node_drops[nid] == {reason: attacked}, (nid, result.node_drops[nid])
    assert result.foreign_syncs == attacked and not result.drops
    events = [r for _, _, r in iter_json(str(path), "/sim/events") if r["kind"] == "foreign_sync"]
    assert len(events) == attacked
    if kind == "sync_ahead":
        assert events[0]["detail"]["tick"] == START + 16
        assert events[0]["detail"]["tick_now"] == START
    got = _arrays(path)
    for name, values in clean_arrays.items():
        assert np.array_equal(got[name], values), name
    assert any("Sync frames not sent by the simulator" in line for line in guard_lines(result))


def test_cmd_of_a_node_not_in_the_scenario_is_dropped(tmp_path, clean):
    """A valid-CRC Cmd of node 14 (id 0x28E; it once ended the run with KeyError: 14) in every
    tick: dropped by the simulator as unknown_node, the run unchanged."""
    _, clean_arrays = clean
    sc, path, result = _run(tmp_path, "unknown_cmd")
    assert result.injected == sc.timing.n_ticks + 1 - START
    assert result.drops == {"unknown_node": result.injected}
    assert load_run(str(path)).drops == {"unknown_node": result.injected}
    got = _arrays(path)
    for name, values in clean_arrays.items():
        assert np.array_equal(got[name], values), name


def test_random_frames_end_in_a_result_and_change_nothing(tmp_path, clean):
    """8 random frames per tick on ids around ours (lengths 0..8): every one is dropped by a
    reason somewhere (this seed: none passes a CRC on an id a node of the run listens to or
    sends on), the run ends, and its figures are the clean run's."""
    _, clean_arrays = clean
    sc, path, result = _run(tmp_path, "random_frames")
    assert result.injected == 8 * (sc.timing.n_ticks + 1 - START)
    assert result.timeouts == 0
    dropped = sum(result.drops.values()) + result.foreign_syncs
    assert dropped == result.injected, result.drops
    got = _arrays(path)
    for name, values in clean_arrays.items():
        assert np.array_equal(got[name], values), name
