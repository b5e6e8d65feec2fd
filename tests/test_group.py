"""NodeGroup: many nodes integrated in one kernel call answer exactly as separate BmsNodes.

Compared byte for byte, every answer frame: a whole Case 1 run and Case 4 in lockstep with ideal
delivery (bus_sim.runners.ideal), and a Case 1 hour with per-receiver frame loss, Est frames overtaking
a Sync (the early-Est rule), reboots and node loss; the timer-driven step of real-time mode.
"""

from __future__ import annotations

import re

import can
import numpy as np
import pytest

from bms_node.group import NodeGroup
from bms_node.node import BmsNode, NodeConfig
from bus_sim.core.engine import plant_frames
from bus_sim.plant.loads import LoadSet
from bus_sim.plant.soc import PlantParams, step_held
from bus_sim.runners.ideal import run_ideal
from dbc.codec import get_codec
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario, loads_scenario


def _case(name: str, hours: float | None = None):
    if hours is None:
        return load_scenario(shipped(name))
    text = re.sub(r"duration_h = [0-9.]+", f"duration_h = {hours}", shipped(name).read_text())
    return loads_scenario(text, source=f"{name}.toml", name=f"{name}_{hours}h")


@pytest.mark.parametrize(("name", "hours"), [("case1", None), ("case4", 3.0)])
def test_group_answers_equal_separate_nodes_over_a_run(name, hours):
    scenario = _case(name, hours)
    single = run_ideal(scenario, "single", record=True)
    group = run_ideal(scenario, "group", record=True)
    n_ticks = scenario.timing.n_ticks + 1
    assert single.ticks == group.ticks == n_ticks
    assert len(single.frames) >= 2 * scenario.n * n_ticks  # Est and Cmd of every node
    assert group.frames == single.frames
    for nid, node in single.nodes.items():
        other = group.nodes[nid]
        assert (node.z_power, node.z_soc, node.max_xi) == (other.z_power, other.z_soc, other.max_xi)
        assert node.drops == other.drops and node.violations == other.violations


class _Singles:
    """Separate BmsNodes, delivered to one by one."""

    def __init__(self, scenario):
        self.nodes = {
            nid: BmsNode(NodeConfig.from_scenario(scenario, nid)) for nid in scenario.node_ids
        }

    def deliver(self, msg, to):
        out = {}
        for nid, node in self.nodes.items():
            if nid in to and node.wants(msg.arbitration_id):
                answers = node.on_frame(msg)
                if answers:
                    out[nid] = answers
        return out


def _wire(answers):
    return {
        nid: [(m.arbitration_id, bytes(m.data)) for m in frames] for nid, frames in answers.items()
    }


def test_group_equals_separate_nodes_under_loss_overtaking_reboot_and_node_loss():
    """Closed loop over one hour of Case 1; every tick at random: each (frame, receiver) lost
    with probability 0.05 (and a corrupted copy of a frame sent now and then), the Sync delivered to a random part of the nodes first and their Est
    frames to the others before those see the Sync, node 2 or 4 rebooted (reset) now and then;
    node 2 silent for ten ticks (dropped by its neighbours, then taken in again), node 4 lost
    from 0.7 h on."""
    scenario = _case("case1", 1.0)
    codec = get_codec()
    rng = np.random.default_rng(2024)
    singles, group = _Singles(scenario), NodeGroup.from_scenario(scenario)
    ids = scenario.node_ids
    period_ms = int(scenario.timing.period_s * 1000)
    dt_h = scenario.timing.period_h
    loads, params = LoadSet(scenario.nodes), PlantParams()
    soc = np.array([n.soc0 for n in scenario.nodes])
    power = np.zeros(len(ids))
    cmd = {codec.frame_id("Cmd", nid): i for i, nid in enumerate(ids)}
    answered = reboots = overtakes = 0

    def both(msg, to):
        nonlocal answered
        if rng.random() < 0.02:  # a corrupted copy first: every receiver's checker drops it
            bad = can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data))
            bad.data[-1] ^= 0x5A
            assert singles.deliver(bad, set(to)) == group.deliver(bad, to) == {}
        mine = [nid for nid in to if rng.random() >= 0.05]  # lost at the others
        a, b = singles.deliver(msg, set(mine)), group.deliver(msg, mine)
        assert _wire(a) == _wire(b)
        answered += len(a)
        return a

    for k in range(scenario.timing.n_ticks + 1):
        live = [nid for nid in ids if not (nid == 4 and k * dt_h >= 0.7)]
        if 100 <= k < 110:
            live.remove(2)  # hears nothing, says nothing
        if k > 5 and rng.random() < 0.05:
            victim = int(rng.choice([nid for nid in live if nid in (2, 4)]))  # 1, 3 count
            singles.nodes[victim].reset()
            group.reset(victim)
            reboots += 1
        alive = np.array([not (nid == 4 and k * dt_h >= 0.7) for nid in ids])
        frames = plant_frames(
            codec, ids, soc, loads(k * dt_h), alive, k, period_ms, lambda _: False
        )
        for msg in frames[:-1]:
            both(msg, live)
        first = [nid for nid in live if rng.random() < 0.5]
        rest = [nid for nid in live if nid not in first]
        replies = []
        for part in (first, rest):
            answers = both(frames[-1], part)
            out = sorted((m for f in answers.values() for m in f), key=lambda m: m.arbitration_id)
            if part is first and rest:
                overtakes += sum(1 for m in out if group.listeners(m.arbitration_id))
                for msg in out:  # overtakes the Sync at the nodes of ``rest``
                    both(msg, rest)
                replies += [(m, first) for m in out]
            else:
                replies += [(m, live) for m in out]
        for msg, to in replies:
            both(msg, to)
            if msg.arbitration_id in cmd:
                power[cmd[msg.arbitration_id]] = codec.decode(msg).signals["PowerSetpoint"]
        soc = step_held(soc, np.where(alive, power, 0.0), dt_h, params)
    assert answered > 300 and reboots > 5 and overtakes > 100
    for nid in ids:
        a, b = singles.nodes[nid], group.nodes[nid]
        assert a.drops == b.drops and sum(a.drops.values()) > 0
        assert (a.neighbour_drops, a.neighbour_rejoins) == (b.neighbour_drops, b.neighbour_rejoins)
        assert a.violations == b.violations
    assert sum(singles.nodes[nid].neighbour_rejoins for nid in ids) > 0
    assert singles.nodes[1].neighbour_drops >= 1  # node 4 went silent


def test_group_step_equals_node_step_in_real_time_mode():
    """The timer-driven step: neighbours heard since the last step, a stalled timer resuming."""
    scenario = _case("case1", 0.2)
    codec = get_codec()
    singles = {nid: BmsNode(NodeConfig.from_scenario(scenario, nid)) for nid in scenario.node_ids}
    group = NodeGroup.from_scenario(scenario)
    rng = np.random.default_rng(3)
    ids = scenario.node_ids
    for tick in range(0, 60):
        if tick % 7 == 3:
            continue  # a stalled timer: the next step resumes
        for i, nid in enumerate(ids):
            meas = codec.encode("Meas", nid, {"SoC": 0.8 - 0.1 * i, "Load": 0.06}, counter=tick)
            singles[nid].on_frame(meas)
            group.deliver(meas, [nid])
        heard = {nid: [j for j in singles[nid].neighbours if rng.random() < 0.8] for nid in ids}
        resume = {nid for nid in ids if tick % 7 == 4}
        expected = {}
        for nid in ids:
            out = singles[nid].step(tick, 10_000.0, heard=heard[nid], resume=nid in resume)
            if out:
                expected[nid] = out
        got = group.step(tick, 10_000.0, heard=heard, resume=resume)
        assert _wire(got) == _wire(expected)
        for frames in got.values():  # each node's Est to its neighbours
            for other in group.listeners(frames[0].arbitration_id):
                singles[other].on_frame(frames[0])
                group.deliver(frames[0], [other])
    assert all(group.nodes[nid].phat == singles[nid].phat for nid in ids)


def test_group_routes_by_frame_id():
    scenario = _case("case1", 0.1)
    group = NodeGroup.from_scenario(scenario)
    codec = get_codec()
    assert group.listeners(codec.frame_id("Sync")) == [1, 2, 3, 4]
    assert group.listeners(codec.frame_id("Meas", 3)) == [3]
    assert group.listeners(codec.frame_id("Est", 1)) == sorted(scenario.neighbours(1))
    assert not group.wants(codec.frame_id("Cmd", 1))
    assert group.on_frame(codec.encode("Cmd", 1, {"PowerSetpoint": 0.1, "Mode": 1})) == []
    with pytest.raises(ValueError, match="twice"):
        NodeGroup([NodeConfig.from_scenario(scenario, 1)] * 2)
