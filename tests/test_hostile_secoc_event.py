"""Event-triggered Est with SecOC on (docs/event_triggered.md section 4, docs/secoc.md section 2).

- The alive counter follows one rule in every profile and mode (dbc/e2e.py): it numbers the
  sender's transmission slots, so an event-triggered Est counts frames sent. The classic layout
  does not carry it; its receivers rebuild it by counting, and no genuine frame is dropped
  (before: the tick was rebuilt, and every Est after a silence was a stale counter).
- With SecOC on, neighbour liveness rests on the authenticated Est, not on the Heartbeat (no
  MAC): a forged Heartbeat every tick does not keep a lost node alive at its neighbours.
"""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

import can
import pytest

from bms_node.trigger import Communication, liveness_ticks
from bus_sim.analysis.outcome import evaluate_log
from bus_sim.analysis.rerun import rerun_log
from bus_sim.logs.log_trace import load_run
from bus_sim.runners.simbus_lockstep import run_simbus
from dbc.codec import get_codec
from dbc.secoc import keys as K
from dbc.secoc.endpoint import SecocEndpoint
from hil_scenarios.loader import loads_scenario

ROOT = Path(__file__).resolve().parents[1]
EVENT_CLASSIC = ROOT / "tests" / "hostile_inputs" / "secoc" / "case1_event_classic.toml"
CODEC = get_codec()


def _scenario(hours: float | None = None, extra: str = ""):
    text = EVENT_CLASSIC.read_text()
    if hours is not None:
        text = re.sub(r"(?m)^duration_h = .*$", f"duration_h = {hours}", text)
    return loads_scenario(text + extra, source=str(EVENT_CLASSIC), base_dir=ROOT / "hil_scenarios")


def _est(node: int, counter: int) -> can.Message:
    return CODEC.encode("Est", node, {"PowerEstimate": 0.06, "SocEstimate": 0.5}, counter=counter)


# ------------------------------------------------------------------ the counter rule, unit level
@pytest.mark.parametrize("profile", ["classic", "fd"])
def test_event_est_counter_survives_silences_in_both_profiles(profile):
    """Node 2 sends an Est now and then (its counter counts its frames); node 1's endpoint gives
    its checker the sender's counter: carried (fd) or rebuilt by counting (classic)."""
    keys = K.simulation_keys(0, K.all_keys([1, 2]))
    tx = SecocEndpoint(profile, keys.subset(K.node_keys(2, [1]), "2"), node_id=2,
                       node_ids=[1, 2], neighbours=[1], epoch=1, counted=("Est",))  # fmt: skip
    rx = SecocEndpoint(profile, keys.subset(K.node_keys(1, [2]), "1"), node_id=1,
                       node_ids=[1, 2], neighbours=[2], epoch=1, counted=("Est",))  # fmt: skip
    checker = CODEC.checker()
    sent = 0
    for tick in range(0, 400, 23):  # silences of 23 ticks: the tick's step is never 1..3
        tx.sync_tick = rx.sync_tick = tick
        wire = tx.protect(_est(2, sent))
        plain = rx.verify(wire)
        assert plain is not None, (tick, rx.drops)
        assert checker.receive(plain) is not None, (tick, checker.drops)
        assert CODEC.decode(plain).counter == sent & 0xF
        sent += 1
    assert checker.drops.total() == 0 and rx.drops.total() == 0


def test_periodic_classic_counter_is_still_the_tick():
    """Not counted (periodic Est, Meas, Cmd): the rebuilt counter is the tick, as before."""
    keys = K.simulation_keys(0, K.all_keys([1, 2]))
    tx = SecocEndpoint("classic", keys.subset(K.node_keys(2, [1]), "2"), node_id=2,
                       node_ids=[1, 2], neighbours=[1], epoch=1)  # fmt: skip
    rx = SecocEndpoint("classic", keys.subset(K.node_keys(1, [2]), "1"), node_id=1,
                       node_ids=[1, 2], neighbours=[2], epoch=1)  # fmt: skip
    for tick in (5, 6, 9, 40):
        tx.sync_tick = rx.sync_tick = tick
        plain = rx.verify(tx.protect(_est(2, tick)))
        assert CODEC.decode(plain).counter == tick & 0xF


# ------------------------------------------------------------------ Case 1, event + classic, 10 h
@pytest.fixture(scope="module")
def event_classic(tmp_path_factory):
    sc = _scenario()
    assert sc.security.profile == "classic" and sc.communication.event
    assert sc.timing.duration_h == 10.0
    log = str(tmp_path_factory.mktemp("event_classic") / "case1_event_classic.mcap")
    return sc, log, run_simbus(sc, log)


def test_event_classic_drops_no_genuine_frame(event_classic):
    _, _, run = event_classic
    sec = run.result.security
    assert sec["drops"] == {} and sec["attack_frames_total"] == 0
    assert run.result.drops.total() == 0  # the simulator's checker (before: 1,155 stale counters)
    node_drops = Counter()
    for drops in run.result.node_drops.values():
        node_drops.update(drops)
    assert node_drops.total() == 0, node_drops  # before: 2,310 stale_counter, 22 repeated
    assert run.result.timeouts == 0 and run.lost == []


def test_event_classic_within_the_paper_bounds(event_classic):
    sc, log, run = event_classic
    outcome = evaluate_log(log, run)
    m = outcome.metrics
    assert outcome.ok, outcome.verdict()
    for name, held in m.checks.items():
        assert held is True, (name, outcome.verdict())  # every bound computed and held
    assert m.err_soc <= m.bound_soc and m.err_power <= m.bound_power  # before: SoC 4.5e-2
    assert m.max_xi_soc < 1.0 and m.max_xi_power < 1.0  # before: 5.9 (SoC)
    assert m.reached == sc.n  # every BESS reached a2 (before: none)
    assert 5 * load_run(log).frame_counts["Est"] <= sc.n * sc.timing.n_ticks  # still event mode


def test_event_classic_rerun_is_identical(event_classic):
    _, log, _ = event_classic
    result = rerun_log(log)
    assert result.identical, result.summary()  # before: DIFFERENT at the first silence


# ------------------------------------------------------------------ liveness from the Est only
LOSS_H = 1.0
FORGED_BEAT = """
[[faults]]
kind = "node_loss"
node = 4
t_h = {loss}

[[faults]]
kind = "forge"
node = 4
messages = ["Heartbeat"]
t_start_h = 0.0
"""


def _neighbours_by_diag(log: str, node: int, period_s: float) -> list[tuple[int, int]]:
    """(tick, live neighbours) from node ``node``'s Diag frames in the log."""
    fid = CODEC.frame_id("Diag", node)
    out = []
    for f in load_run(log, keep_frames=True).frames:
        if f.arbitration_id == fid:
            out.append((int(f.timestamp // period_s), CODEC.decode(f).signals["Neighbours"]))
    return out


def test_liveness_bound_with_security_is_max_silence_based():
    comm = Communication(est="event", max_silence=60)
    assert liveness_ticks(comm, 3, 10) == 12  # Heartbeat and Est
    assert liveness_ticks(comm, 3, 10, authenticated=True) == 62  # the authenticated Est only
    assert liveness_ticks(Communication(), 3, 10, authenticated=True) == 3  # periodic: unchanged


def test_forged_heartbeat_does_not_keep_a_lost_node_alive(tmp_path):
    sc = _scenario(2.0, FORGED_BEAT.format(loss=LOSS_H))
    log = str(tmp_path / "forged_beat.mcap")
    run = run_simbus(sc, log)
    sec = run.result.security
    # a Heartbeat has no MAC: the forgeries cross (every tick, also after node 4 is gone)
    assert sec["attack_frames"]["forge"] >= sc.timing.n_ticks - 10
    assert sec["forged_accepted"] > 0
    period = sc.timing.period_s
    loss_tick = round(LOSS_H * 3600 / period)
    est4 = CODEC.frame_id("Est", 4)
    last_est = max(
        int(f.timestamp // period)
        for f in load_run(log, keep_frames=True).frames
        if f.arbitration_id == est4
    )
    assert last_est < loss_tick
    # the documented bound (docs/event_triggered.md section 4): from its last authenticated Est
    bound = sc.communication.max_silence - 1 + sc.timing.silence_ticks
    dropped_by = last_est + bound + 1  # the first tick at which it is too long silent
    for nb in sc.neighbours(4):
        diags = _neighbours_by_diag(log, nb, period)
        # alive: never dropped (its Est at least every max_silence ticks)
        assert all(n == 2 for t, n in diags if 10 < t < loss_tick), (nb, diags[:50])
        after = [n for t, n in diags if t >= dropped_by]
        assert after and all(n == 1 for n in after), (nb, dropped_by, diags)  # before: 2
