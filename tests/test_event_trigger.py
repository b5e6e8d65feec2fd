"""Event-triggered Est (bms_node/trigger.py, docs/event_triggered.md).

The trigger fires exactly when its rule says (a node fed frames); its alive counter counts
frames, so long silences are not stale; no node is dropped as silent while alive; the paper's
bounds hold on Case 1 with the default sigma (bus run and reference runner) with at least 5x
fewer Est frames; a sigma far above the bound is warned about and its funnel escapes counted;
bad [communication] fields are one-line errors; runs other than the simulated bus refuse it.
"""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest

from bms_node.node import BmsNode, NodeConfig
from bms_node.trigger import Communication, sigma_bound
from bus_sim.analysis.metrics import compute
from bus_sim.logs.log_trace import load_run
from bus_sim.reference.runner import simulate
from bus_sim.runners import run, run_simbus
from dbc.codec import get_codec
from dbc.errors import BessHilError, ScenarioError
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario, loads_scenario

CODEC = get_codec()


def _event_case(sigma: float | None = None, hours: float | None = None):
    text = shipped("case1_event").read_text()
    if sigma is not None:
        text = re.sub(r"^sigma = [0-9.]+", f"sigma = {sigma}", text, flags=re.M)
    if hours is not None:
        text = re.sub(r"duration_h = [0-9.]+", f"duration_h = {hours}", text)
    return loads_scenario(text, source="case1_event.toml")


def _feed(node: BmsNode, tick: int, soc: float, load: float, nb_est=None):
    """One tick: Meas, Sync, then the neighbours' Est frames of that tick; the node's answers."""
    node.on_frame(CODEC.encode("Meas", node.node_id, {"SoC": soc, "Load": load}, counter=tick))
    out = node.on_frame(CODEC.encode("Sync", None, {"Tick": tick, "PeriodMs": 10000}))
    for j, (p, e, counter) in (nb_est or {}).items():
        node.on_frame(
            CODEC.encode("Est", j, {"PowerEstimate": p, "SocEstimate": e}, counter=counter)
        )
    return out


def test_trigger_fires_exactly_when_its_rule_says():
    sc = _event_case()
    comm = sc.communication
    node = BmsNode(NodeConfig.from_scenario(sc, 1))
    sent_at, silent_at = [], []
    counters = {2: 0, 4: 0}
    for k in range(400):
        # the node's state before the tick, to evaluate the rule independently afterwards
        before = (node.sent, node.sent_tick)
        soc, load = 0.8 - 1e-4 * k, 0.06 + 0.01 * math.sin(k / 40)
        nb = {}
        if k % 7 == 0:  # the neighbours send now and then (their alive counters count frames)
            for j in counters:
                nb[j] = (0.065, 0.65, counters[j])
                counters[j] += 1
        out = _feed(node, k, soc, load, nb)
        est = [m for m in out if m.arbitration_id == CODEC.frame_id("Est", 1)]
        t = k * 10.0 / 3600.0
        rho = (node.est_power.funnel(t), node.est_soc.funnel(t))
        moved = (abs(node.phat - before[0][0]), abs(node.ehat - before[0][1]))
        limit = [comm.sigma * r * max(0.0, 1.0 - x) for r, x in zip(rho, node.step_xi)]
        expect = (
            before[1] is None
            or k - before[1] >= comm.max_silence
            or moved[0] > limit[0]
            or moved[1] > limit[1]
        )
        assert bool(est) == expect, f"tick {k}"
        (sent_at if est else silent_at).append(k)
        if est:  # the sent values are those the frame decodes to
            d = CODEC.decode(est[0])
            assert (d.signals["PowerEstimate"], d.signals["SocEstimate"]) == node.sent
            assert d.counter == (len(sent_at) - 1) & 0xF  # one step per frame sent
    assert len(sent_at) > 10 and len(silent_at) > 100
    # gaps never exceed max_silence, and a refresh fires exactly at it
    gaps = np.diff(sent_at)
    assert gaps.max() == comm.max_silence
    assert node.drops.total() == 0  # the neighbours' frame counters were never stale
    assert node.neighbour_drops == 0  # their Heartbeat-free silences stayed within the limit


def test_counter_counts_frames_so_a_long_silence_is_not_stale():
    rx = CODEC.checker()
    for counter in range(40):  # frames 40 ticks apart each: only the frame count matters
        msg = CODEC.encode("Est", 3, {"PowerEstimate": 0.06, "SocEstimate": 0.5}, counter=counter)
        assert rx.receive(msg) is not None
    assert rx.drops.total() == 0


@pytest.fixture(scope="module")
def bus_run(tmp_path_factory):
    sc = load_scenario(shipped("case1_event"))
    path = str(tmp_path_factory.mktemp("event") / "case1_event.mcap")
    result = run_simbus(sc, path)
    return sc, result, load_run(path)


def test_case1_event_on_the_bus_within_paper_bounds(bus_run):
    sc, result, logged = bus_run
    metrics = compute(logged.trace, sc)
    assert all(metrics.within_bounds.values()), metrics.within_bounds
    assert metrics.violations == 0
    n_est = result.result.frame_counts["Est"]
    assert 5 * n_est <= logged.trace.alive.sum()  # at least 5x fewer Est frames than ticks
    assert logged.trace.est_sent.sum() == n_est  # /node/state agrees with the frames
    # the metrics come from every node's estimate at every tick, not held frame values
    assert logged.trace.est_sent.mean() < 0.2 and np.all(np.diff(logged.trace.ehat[:, 0]) != 0)


def test_no_node_dropped_as_silent_while_alive(bus_run):
    sc, result, _ = bus_run
    assert result.lost == []
    for nid, drops in result.result.node_drops.items():
        assert drops.total() == 0, (nid, drops)  # no stale_counter, no repeated counter


def test_single_nodes_and_a_group_answer_alike_and_keep_every_neighbour():
    from bus_sim.runners.ideal import run_ideal

    sc = _event_case(hours=3.0)
    single = run_ideal(sc, "single", record=True)
    group = run_ideal(sc, "group", record=True)
    assert group.frames == single.frames  # one kernel, bit for bit, with the trigger
    est = {CODEC.frame_id("Est", nid) for nid in sc.node_ids}
    n_est = sum(1 for fid, _ in group.frames if fid in est)
    assert 0 < 4 * n_est < sc.n * single.ticks  # the trigger is on
    for node in group.nodes.values():
        assert node.neighbour_drops == 0 and node.drops.total() == 0


def test_reference_runner_within_bounds_and_5x_fewer():
    sc = load_scenario(shipped("case1_event"))
    assert sc.warnings == ()  # the default sigma is below the bound
    assert sc.communication.sigma <= sigma_bound(2.0, sc.timing.period_h)
    trace = simulate(sc, "fixed")
    metrics = compute(trace, sc)
    assert all(metrics.within_bounds.values()), metrics.within_bounds
    assert 5 * trace.est_sent.sum() <= trace.alive.sum()


def test_sigma_far_above_the_bound_is_warned_and_escapes_counted():
    sc = _event_case(sigma=0.9)
    assert any("sigma = 0.9 is above the sufficient bound" in w for w in sc.warnings)
    trace = simulate(sc, "fixed")
    metrics = compute(trace, sc)
    assert metrics.violations > 0 and not metrics.funnel_held
    assert len(trace.violations) == metrics.violations
    assert np.isfinite(trace.phat).all() and np.isfinite(trace.ehat).all()


@pytest.mark.parametrize(
    ("table", "field"),
    [
        ('est = "sometimes"', "communication.est"),
        ('est = "event"\nsigma = 1.5', "communication.sigma"),
        ('est = "event"\nmax_silence = 0', "communication.max_silence"),
        ('est = "event"\nsigmaa = 0.1', "communication.sigmaa"),
    ],
)
def test_bad_communication_fields_are_one_line_errors(table, field):
    text = shipped("case1").read_text() + f"\n[communication]\n{table}\n"
    with pytest.raises(ScenarioError) as err:
        loads_scenario(text, source="bad.toml")
    assert field in str(err.value) and "\n" not in str(err.value)


def test_event_needs_ppc_and_the_simulated_bus(tmp_path):
    text = shipped("case1_event").read_text().replace('kind = "ppc"', 'kind = "linear"')
    with pytest.raises(ScenarioError, match="communication.est"):
        loads_scenario(text, source="lin.toml")
    sc = _event_case(hours=0.1)
    with pytest.raises(BessHilError, match="est = .event. in lockstep on virtual"):
        run(sc, str(tmp_path / "x.mcap"), interface="virtual")


def test_periodic_scenario_is_unchanged():
    sc = load_scenario(shipped("case1"))
    assert not sc.communication.event
    assert dataclasses.replace(sc.communication) == Communication()


@pytest.fixture(scope="module")
def short_event_log(tmp_path_factory):
    sc = _event_case(hours=1.0)
    path = tmp_path_factory.mktemp("short") / "case1_event_1h.mcap"
    run_simbus(sc, str(path))
    return path


def test_rerun_of_an_event_log_is_exact(short_event_log):
    from bus_sim.analysis.rerun import rerun_log

    result = rerun_log(str(short_event_log))
    assert result.identical, result.summary()
    assert result.compared["Est"] > 0 and result.compared["Heartbeat"] > 0


def test_report_of_an_event_log_has_its_figures_beside_periodic(short_event_log, tmp_path):
    from bus_sim.cli import main

    out = tmp_path / "report"
    assert main(["report", str(short_event_log), "-o", str(out)]) == 0
    for name in ("frames.png", "bus_load.png", "funnel.png", "comparison.png"):
        assert (out / name).stat().st_size > 0, name
    index = (out / "index.md").read_text()
    assert "ppc (bus), event" in index and "ppc (bus), periodic" in index


def test_plant_bitrate_needs_the_plant_channel():
    text = (
        shipped("case1")
        .read_text()
        .replace("silence_ticks = 3", "silence_ticks = 3\nplant_bitrate = 1000000")
    )
    with pytest.raises(ScenarioError, match="timing.plant_bitrate"):
        loads_scenario(text, source="bad.toml")


def test_symmetric_coupling_cancels_in_pairs_and_periodic_path_is_untouched():
    from bms_node.estimators import PPCEstimator
    from bms_node.kernel import integrate

    est = PPCEstimator(k=3e-3, k_r=5.0, rho0=0.1, rho_inf=0.005, lam=2.0)
    rng = np.random.default_rng(15)
    n = 6
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n) if rng.random() < 0.6]
    owner = np.array([a for a, b in pairs] + [b for a, b in pairs])
    other = np.array([b for a, b in pairs] + [a for a, b in pairs])
    order = np.lexsort((other, owner))
    owner, other = owner[order], other[order]
    z = rng.normal(0, 0.01, (1, n))
    x = rng.normal(0.5, 0.02, (1, n))
    sent = z + x + rng.normal(0, 0.002, (1, n))  # held values, off the current ones
    t0, dt = np.full(n, 0.5), np.full(n, 10 / 3600)
    args = ([est], [1], t0, dt, z, x, sent[:, other], owner)
    res = integrate(*args, own=sent)
    # one sub-step: the coupling uses s_i - s_j on both ends, so it sums to zero
    mean_new = res.z.mean()
    assert mean_new == pytest.approx(z.mean() * (1 - 5.0 * dt[0]), abs=1e-15)
    # the periodic path (own=None) is the old z + x form, not the held one
    periodic = integrate(*args)
    assert not np.array_equal(periodic.z, res.z)
    # own equal to z + x is the periodic scheme (up to rounding)
    same = integrate(*args, own=z + x)
    np.testing.assert_allclose(same.z, periodic.z, rtol=0, atol=1e-15)


def test_an_unsent_est_survives_congestion_until_a_newer_one():
    # fleet127_event's first tick offers every node's first Est at once: more than a 100 ms
    # slot at 125 kbit/s; under congestion a node's next answer (Cmd only) must not replace it
    text = re.sub(
        r"duration_h = [0-9.]+", "duration_h = 0.05", shipped("fleet127_event").read_text()
    )
    sc = loads_scenario(text, source="fleet127_event.toml")
    with pytest.warns(Warning, match="overloaded"):
        run = run_simbus(sc, None)
    assert run.bus[0].offered_worst > 1.0  # the congestion is real
    assert run.result.frame_counts["Est"] >= sc.n  # every node's first Est got through
    assert run.result.timeouts == 0  # the plant channel is not congested
