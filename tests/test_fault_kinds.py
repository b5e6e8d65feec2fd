"""The fault kinds of issue 7 beyond frame loss: reboot, stuck estimate, frozen counter, bad CRC,
corrupt payload, wrong DLC, spoof, babble, delay (bus_sim/faults/kinds.py), on Case 1."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from bus_sim.analysis.metrics import compute
from bus_sim.analysis.rerun import rerun_log
from bus_sim.logs.log_trace import load_run
from bus_sim.mcaplog import iter_json
from bus_sim.runners import run_in_loop
from dbc.codec import get_codec
from dbc.e2e import e2e_crc
from dbc.errors import ScenarioError
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario


def _case1(tmp_path: Path, faults: str, duration_h: float = 10.0, name: str = "f") -> Path:
    text = Path(shipped("case1")).read_text()
    if duration_h != 10.0:
        text = text.replace("duration_h = 10.0", f"duration_h = {duration_h}")
    path = tmp_path / f"{name}.toml"
    path.write_text(text + "\n" + faults)
    return path


#: Events of the simulator's own checks (bus_sim/core/plantguard.py, engine.py), tested in
#: tests/test_hostile_plant.py and tests/test_hostile_frames.py: not the fault windows.
GUARD_EVENTS = ("plant_clamp", "watchdog", "foreign_sync")


def _events(log: Path) -> list[dict]:
    return [
        rec for _, _, rec in iter_json(str(log), "/sim/events") if rec["kind"] not in GUARD_EVENTS
    ]


# ------------------------------------------------------------------------------------ reboot
def test_reboot_at_4h_rejoins_and_the_average_recovers_at_k_r(tmp_path):
    """Node 2 reboots at t = 4 h (BmsNode.reset(): z = 0). Measured (Case 1, 10 s ticks):

    * its first Est after the reboot is its own measurement (z = 0): Ehat_2 jumps by
      0.028, |xi| up to 5.7 on its edges -- funnel escapes from 4.0 h to 4.56 h, each reported
      with its time and edge; the neighbours never drop it (it answers every tick);
    * its estimates are back inside the steady-state bound (Diam * rho_inf / 2 = 5e-3) of the
      network average 0.43 h (26 min) after the reboot, and stay there; the test allows 0.6 h;
    * the error of the network average, mean_i(xhat_i - x_i) = mean(z), jumps by
      -z_2(4 h) / 4 = 7.0e-3 and decays like exp(-k_r (t - 4)), k_r = 5/h: 4.10e-3 at
      4.1 h (predicted 4.26e-3), fitted rate 4.4/h over the first 0.2 h (test: within 15 %),
      slower later (3.3/h over the first hour: the sample-and-hold coupling does not cancel
      pairwise exactly while the re-opened funnels sit near their edge); the largest gap to
      the prediction over 4..6 h is 3.7e-4, 5.3 % of the jump (test: 8 %);
    * the metrics (steady state checked outside the re-settling hour) are within bounds but
      the funnel.
    """
    # 6.5 h: the reboot at 4 h, its 4..6 h decay and a settled half hour after the resettle hour
    reboot = '[[faults]]\nkind = "reboot"\nnode = 2\nt_h = 4.0\n'
    scenario = load_scenario(_case1(tmp_path, reboot, duration_h=6.5))
    log = tmp_path / "reboot.mcap"
    result = run_in_loop(scenario, str(log), reply_timeout_s=2.0)
    assert result.timeouts == 0
    assert result.node_faults[2].rebooted == 1440
    assert [(e["kind"], e["node"], e["t_h"]) for e in _events(log)] == [("reboot", 2, 4.0)]

    run = load_run(str(log))
    tr = run.trace
    t = tr.t
    k4 = int(np.searchsorted(t, 4.0))
    assert t[k4] == pytest.approx(4.0)
    # rejoins with z = 0: its Est at the reboot tick is its Meas
    assert tr.ehat[k4, 1] == pytest.approx(tr.soc[k4, 1], abs=1e-5)
    assert tr.phat[k4, 1] == pytest.approx(tr.load[k4, 1], abs=1e-5)
    assert abs(tr.ehat[k4 - 1, 1] - tr.soc[k4 - 1, 1]) > 0.02  # it had z_2 = -0.028 before
    assert tr.alive.all()

    # back inside the bound
    bound = 2 * scenario.estimator.soc.rho_inf / 2
    e_avg = tr.soc.mean(axis=1)
    p_avg = tr.load.mean(axis=1)
    err2 = np.maximum(np.abs(tr.ehat[:, 1] - e_avg), np.abs(tr.phat[:, 1] - p_avg))
    outside = np.flatnonzero((err2 > bound) & (t >= 4.0))
    assert outside.size > 0
    back_after_h = t[outside[-1] + 1] - 4.0
    assert 0.2 < back_after_h < 0.6, back_after_h

    # funnel escapes: reported with time and edge, only after the reboot
    assert tr.violations
    edges = set(scenario.edges)
    assert all(4.0 <= v.t < 4.7 and v.edge in edges and v.value >= 1.0 for v in tr.violations)
    assert {v.edge for v in tr.violations} >= {(1, 2), (2, 3)}

    # the error of the average decays at k_r
    avg_err = tr.ehat.mean(axis=1) - e_avg
    baseline = avg_err[k4 - 180 : k4].mean()  # what it was before (-1.4e-5)
    d = avg_err - baseline
    d0 = d[k4]
    assert d0 == pytest.approx(-(tr.ehat[k4 - 1, 1] - tr.soc[k4 - 1, 1]) / 4, rel=0.05)
    k_r = scenario.estimator.soc.k_r
    window = slice(k4, k4 + 721)  # 4..6 h
    predicted = d0 * np.exp(-k_r * (t[window] - 4.0))
    assert np.abs(d[window] - predicted).max() < 0.08 * abs(d0)
    first = slice(k4, k4 + 73)  # 4..4.2 h
    rate = -np.polyfit(t[first] - 4.0, np.log(np.abs(d[first])), 1)[0]
    assert rate == pytest.approx(k_r, rel=0.15), rate

    m = compute(tr, run.scenario)
    assert not m.funnel_held
    assert all(ok for name, ok in m.within_bounds.items() if name != "funnel held")


# ------------------------------------------------------------------------- bad frames, each
T0, T1 = 0.25, 0.75  # the bad frames' window, h, in a 1 h run
WINDOW = f"t_start_h = {T0}\nt_end_h = {T1}\n"
N_WINDOW = 180  # ticks in [0.25, 0.75) h at 10 s


def _crc_differs(a: int, b: int) -> bool:
    """CRC-8 is affine: two ids give different CRCs for every payload or for none."""
    data = bytes(8)
    return e2e_crc(a, data) != e2e_crc(b, data)


# kind, extra params, node, the receivers' drop reason, who receives the bad frames
CASES = {
    "bad_crc": ("", 2, "bad_crc"),
    "wrong_dlc": ('dlc = 5\nmessages = ["Est", "Cmd"]\n', 2, "wrong_length"),
    "frozen_counter": ('messages = ["Est", "Diag"]\n', 2, "repeated_counter"),
    "corrupt": (
        'rate = 0.3\nbits = 2\nseed = 5\nmessages = ["Est", "Cmd", "Diag"]\n',
        3,
        "bad_crc",
    ),
    "spoof": ("as_node = 2\n", 4, "bad_crc"),
    "spoof_valid": ('as_node = 2\ncrc = "valid"\n', 4, "repeated_counter"),
    "babble": ("count = 40\n", 4, "sync_period"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_frames_are_dropped_and_counted_by_reason(tmp_path, case):
    extra, node, reason = CASES[case]
    kind = case.removesuffix("_valid")
    fault = f'[[faults]]\nkind = "{kind}"\nnode = {node}\n{WINDOW}{extra}'
    scenario = load_scenario(_case1(tmp_path, fault, duration_h=1.0))
    log = tmp_path / "bad.mcap"
    result = run_in_loop(scenario, str(log), reply_timeout_s=2.0)
    assert result.timeouts == 0
    codec = get_codec()

    if kind in ("spoof", "babble"):  # sent by the simulator
        bad_est = bad_all = result.fault_frames[kind]
        assert bad_all == N_WINDOW * (40 if kind == "babble" else 1)
        receivers = scenario.node_ids if kind == "babble" else scenario.neighbours(2)
        if kind == "spoof" and reason == "bad_crc":
            assert _crc_differs(codec.frame_id("Est", 2), codec.frame_id("Est", 4))
    else:  # applied in the node
        applied = result.node_faults[node].applied
        bad_est = applied[(kind, "Est")]
        bad_all = sum(applied.values())
        assert bad_est > 0.2 * N_WINDOW
        receivers = scenario.neighbours(node)
    for nid in scenario.node_ids:
        drops = result.node_drops[nid]
        if nid in receivers:
            assert drops[reason] == bad_est, (nid, drops)
            # a valid frame after 3 or more lost ones resynchronises the counter (stale_counter)
            assert set(drops) <= {reason, "stale_counter"}, drops
            assert drops["stale_counter"] <= max(1, bad_est // 10)
        else:
            assert not drops, (nid, drops)
    # the simulator checks every frame too, and so does the log reader
    if kind == "babble":  # on the Sync id: Syncs the simulator did not send
        assert result.foreign_syncs == bad_all and not result.drops, result.drops
    else:
        assert result.drops[reason] == bad_all, result.drops
    logged = load_run(str(log))
    # the log reader checks CRC, length and the Sync sequence of every frame, counters of Est
    assert logged.drops[reason] == (bad_est if reason == "repeated_counter" else bad_all)
    tr = logged.trace
    assert np.isfinite(tr.phat).all() and np.isfinite(tr.ehat).all()
    assert all(v.edge in scenario.edges and T0 <= v.t for v in tr.violations)
    m = compute(tr, logged.scenario)
    assert m.funnel_held, tr.violations[:3]
    events = _events(log)
    assert [(e["kind"], e["node"], e["detail"]["phase"]) for e in events] == [
        (kind, node, "start"),
        (kind, node, "end"),
    ]
    assert events[0]["t_h"] == T0 and events[1]["t_h"] == T1


def test_stuck_estimate_is_accepted_and_its_cmd_follows_the_true_estimate(tmp_path):
    """A stuck Est is a valid frame: nothing is dropped; the network is pulled by a value that
    does not move. Measured on Case 1 (node 2 stuck from 1 h to 2 h of a 3 h run): funnel held
    (max |xi| 0.968, the initial transient's), no drops."""
    fault = '[[faults]]\nkind = "stuck_estimate"\nnode = 2\nt_start_h = 1.0\nt_end_h = 2.0\n'
    scenario = load_scenario(_case1(tmp_path, fault, duration_h=3.0))
    log = tmp_path / "stuck.mcap"
    result = run_in_loop(scenario, str(log), reply_timeout_s=2.0)
    assert result.node_faults[2].applied[("stuck_estimate", "Est")] == 360
    assert not any(result.node_drops.values()) and not result.drops
    tr = load_run(str(log)).trace
    k0, k1 = 360, 720
    assert (tr.ehat[k0:k1, 1] == tr.ehat[k0 - 1, 1]).all()
    assert (tr.phat[k0:k1, 1] == tr.phat[k0 - 1, 1]).all()
    assert tr.ehat[k1, 1] != tr.ehat[k0 - 1, 1]  # moving again after the window
    assert np.ptp(tr.power[k0:k1, 1]) > 1e-4  # its Cmd follows its true estimate
    assert np.isfinite(tr.ehat).all()


def test_delay_is_deterministic_and_drops_nothing(tmp_path):
    """Node 1's Est frames reach nodes 2 and 4 4..7 ticks late (jitter 3) for half an hour:
    held and released in order (no counter drops), identical logs in two runs. The delayed
    edges leave the funnel (max |xi| 1.08): reported with time and edge."""
    fault = (
        '[[faults]]\nkind = "delay"\nnode = 1\nt_start_h = 1.0\nt_end_h = 1.5\n'
        "ticks = 4\njitter = 3\nseed = 2\n"
    )
    scenario = load_scenario(_case1(tmp_path, fault, duration_h=2.0))
    logs = [tmp_path / "d1.mcap", tmp_path / "d2.mcap"]
    results = [run_in_loop(scenario, str(p), reply_timeout_s=2.0) for p in logs]
    r = results[0]
    assert not any(r.node_drops.values()) and not r.drops
    assert r.node_faults[2].held == r.node_faults[4].held >= N_WINDOW
    assert r.node_faults[3].held == 0 and r.node_faults[1].held == 0
    frames = [load_run(str(p), keep_frames=True).frames for p in logs]
    assert [(f.timestamp, f.arbitration_id, bytes(f.data)) for f in frames[0]] == [
        (f.timestamp, f.arbitration_id, bytes(f.data)) for f in frames[1]
    ]
    tr = load_run(str(logs[0])).trace
    assert tr.violations
    assert all(1.0 <= v.t < 2.0 and v.edge in scenario.edges for v in tr.violations)
    assert np.isfinite(tr.phat).all()


def test_every_fault_kind_at_once_is_deterministic(tmp_path):
    faults = "".join(
        f"[[faults]]\n{row}\n"
        for row in (
            'kind = "reboot"\nnode = 3\nt_h = 0.5',
            'kind = "stuck_estimate"\nnode = 1\nt_start_h = 0.2\nt_end_h = 0.3',
            'kind = "frozen_counter"\nnode = 2\nt_start_h = 0.3\nt_end_h = 0.35',
            'kind = "bad_crc"\nnode = 4\nt_start_h = 0.1\nt_end_h = 0.6\nrate = 0.2\nseed = 3',
            'kind = "corrupt"\nt_start_h = 0.1\nt_end_h = 0.6\nrate = 0.05\nseed = 4',
            'kind = "wrong_dlc"\nnode = 1\nt_start_h = 0.4\nt_end_h = 0.45\ndlc = 0',
            'kind = "spoof"\nnode = 2\nas_node = 3\nt_start_h = 0.1\nt_end_h = 0.7',
            'kind = "babble"\nnode = 1\nt_start_h = 0.6\nt_end_h = 0.65\nid = 0x181',
            'kind = "delay"\nt_start_h = 0.7\nt_end_h = 0.8\nticks = 2\njitter = 1',
            'kind = "frame_loss"\nt_start_h = 0.1\nrate = 0.02\nseed = 1',
        )
    )
    scenario = load_scenario(_case1(tmp_path, faults, duration_h=1.0))
    logs = [tmp_path / "all1.mcap", tmp_path / "all2.mcap"]
    results = [run_in_loop(scenario, str(p), reply_timeout_s=2.0) for p in logs]
    assert results[0].timeouts == 0
    assert results[0].node_drops == results[1].node_drops
    frames = [load_run(str(p), keep_frames=True).frames for p in logs]
    assert [(f.timestamp, f.arbitration_id, bytes(f.data)) for f in frames[0]] == [
        (f.timestamp, f.arbitration_id, bytes(f.data)) for f in frames[1]
    ]
    kinds = {e["kind"] for e in _events(logs[0])}
    assert kinds == {
        "reboot",
        "stuck_estimate",
        "frozen_counter",
        "bad_crc",
        "corrupt",
        "wrong_dlc",
        "spoof",
        "babble",
        "delay",
        "frame_loss",
    }
    tr = load_run(str(logs[0])).trace
    assert np.isfinite(tr.phat).all() and np.isfinite(tr.ehat).all()
    assert all(math.isfinite(v.value) and v.edge in scenario.edges for v in tr.violations)
    # bess-hil rerun reproduces the node-side faults byte by byte
    rerun = rerun_log(str(logs[0]))
    assert rerun.difference is None and rerun.ticks == scenario.timing.n_ticks + 1


@pytest.mark.parametrize(
    ("row", "field", "words"),
    [
        ('kind = "delay"\nticks = 15', "faults[0].ticks", "outside [0, 14]"),
        ('kind = "corrupt"\nrate = 2.0', "faults[0].rate", "outside [0, 1]"),
        ('kind = "corrupt"\nrat = 0.1', "faults[0].rat", "did you mean 'rate'?"),
        ('kind = "spoof"\nnode = 2', "faults[0].as_node", "missing required key"),
        ('kind = "spoof"\nnode = 2\nas_node = 2', "faults[0].as_node", "another node"),
        ('kind = "bad_crc"\nmessages = ["Sync"]', "faults[0].messages", "expected a list"),
        ('kind = "babble"\ndata = "zz"', "faults[0].data", "expected hex bytes"),
    ],
)
def test_bad_fault_parameters_name_the_field(tmp_path, row, field, words):
    with pytest.raises(ScenarioError) as info:  # when the scenario is loaded, not at tick 0
        load_scenario(_case1(tmp_path, f"[[faults]]\n{row}\nt_start_h = 1.0\n"))
    msg = str(info.value)
    assert field in msg and words in msg and "\n" not in msg
