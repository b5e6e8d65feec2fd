"""The sensor fault kinds (issue 29): ``stuck``, ``drift`` and ``dropout`` of a measured signal
(hil_scenarios/faults.py, applied in bus_sim/faults/sensors.py), their one-line errors, their
refusal without ``[sensors]``, and what each does to the frames and to the node's own SoC."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus_sim.cli.summary import soc_error_line
from bus_sim.faults.sensors import SensorFaults
from bus_sim.mcaplog import McapReader, iter_json
from bus_sim.runners import run_in_loop
from dbc.codec import get_codec
from dbc.errors import ScenarioError
from hil_scenarios import faults as fault_table
from hil_scenarios import shipped
from hil_scenarios.loader import loads_scenario
from hil_scenarios.variants import cut_duration

CASE = shipped("case1_battery")
HOURS = 0.1  # 37 ticks of 10 s
PERIOD_H = 10.0 / 3600.0
Q_AH = 100.0  # the ecm_example cell, 14s1p


def _rows(*rows: str) -> str:
    return "".join(f"\n[[faults]]\n{row}\n" for row in rows)


def _scenario(*rows: str):
    sc = loads_scenario(CASE.read_text() + _rows(*rows), str(CASE))
    return cut_duration(sc, HOURS)


STUCK = (
    'kind = "stuck"\nsignal = "current"\nnode = 1\nt_start_h = 0.02\nt_end_h = 0.08\nvalue = 40.0'
)
DROPOUT = 'kind = "dropout"\nsignal = "current"\nnode = 2\nt_start_h = 0.02\nt_end_h = 0.08'
LOAD_DROPOUT = 'kind = "dropout"\nsignal = "load"\nnode = 4\nt_start_h = 0.02\nt_end_h = 0.08'
DRIFT = 'kind = "drift"\nsignal = "voltage"\nnode = 3\nt_start_h = 0.02\nrate = 10.0'


# ---- the table: typed specs, one-line errors, the refusal -------------------------------------


def test_the_sensor_kinds_are_in_the_one_table_with_typed_specs():
    assert fault_table.SENSOR_KINDS == ("stuck", "drift", "dropout")
    assert set(fault_table.SENSOR_KINDS) <= set(fault_table.kind_names())
    sc = _scenario(STUCK, DROPOUT, DRIFT)
    stuck, dropout, drift = sc.fault_specs
    assert stuck.params == fault_table.Stuck(signal="current", value=40.0)
    assert dropout.params == fault_table.Dropout(signal="current")
    assert drift.params == fault_table.Drift(signal="voltage", rate=10.0)
    assert drift.node == 3 and drift.k1 == math.inf


@pytest.mark.parametrize(
    "row, field",
    [
        ('kind = "stuck"\nt_h = 0.0', "faults[0].signal"),
        ('kind = "stuck"\nt_h = 0.0\nsignal = "temperature"', "faults[0].signal"),
        ('kind = "stuck"\nt_h = 0.0\nsignal = "voltage"\nvalue = 300.0', "faults[0].value"),
        ('kind = "stuck"\nt_h = 0.0\nsignal = "load"\nvalue = "high"', "faults[0].value"),
        ('kind = "drift"\nt_h = 0.0\nsignal = "current"', "faults[0].rate"),
        ('kind = "drift"\nt_h = 0.0\nsignal = "current"\nrate = 1e4', "faults[0].rate"),
        ('kind = "dropout"\nt_h = 0.0\nsignal = "voltage"\nrate = 1.0', "faults[0].rate"),
        ('kind = "dropout"\nt_h = 0.0\nsignal = "voltage"\nnode = 9', "faults[0].node"),
    ],
)
def test_bad_sensor_fault_rows_are_one_line_naming_the_field(row, field):
    with pytest.raises(ScenarioError) as exc:
        loads_scenario(CASE.read_text() + _rows(row), str(CASE))
    text = str(exc.value)
    assert field in text and "\n" not in text


@pytest.mark.parametrize("kind", ["stuck", "drift", "dropout"])
def test_sensor_faults_are_refused_without_sensors_in_one_line(kind):
    row = f'kind = "{kind}"\nt_h = 0.0\nsignal = "current"\nrate = 1.0'
    if kind != "drift":
        row = row.replace("\nrate = 1.0", "")
    for text in (
        shipped("case1").read_text() + _rows(row),  # the ideal plant: no sensors at all
        CASE.read_text().replace("[sensors]\n", "[sensors]\nenabled = false\n") + _rows(row),
    ):
        with pytest.raises(ScenarioError) as exc:
            loads_scenario(text, str(CASE))
        msg = str(exc.value)
        assert "faults[0].kind" in msg and "[sensors]" in msg and "\n" not in msg


# ---- the layer: what each kind does to the measured values ------------------------------------


def test_stuck_holds_drift_grows_linearly_dropout_is_not_available():
    sc = _scenario(
        'kind = "stuck"\nsignal = "voltage"\nnode = 1\nt_start_h = 0.02',
        'kind = "drift"\nsignal = "current"\nt_start_h = 0.02\nt_end_h = 0.05\nrate = 3.0',
        'kind = "dropout"\nsignal = "load"\nnode = 2\nt_start_h = 0.03\nt_end_h = 0.04',
    )
    faults = SensorFaults(sc)
    k0 = sc.timing.tick_at(0.02)
    seen = []
    for tick in range(sc.timing.n_ticks + 1):
        values = np.vstack([np.full(4, 50.0 + tick), np.full(4, 5.0), np.full(4, 0.06)])
        faults.apply(tick, values)
        seen.append(values.copy())
    v = np.array([s[0] for s in seen])
    assert v[k0 - 1, 0] == 50.0 + k0 - 1 and (v[k0:, 0] == 50.0 + k0).all()  # stuck at k0's
    assert (v[:, 1] == 50.0 + np.arange(len(v))).all()  # node 2's voltage untouched
    i = np.array([s[1] for s in seen])
    k1 = sc.timing.tick_at(0.05)
    grown = i[k0:k1, 0] - 5.0
    assert grown == pytest.approx(3.0 * PERIOD_H * np.arange(k1 - k0))  # linear from 0
    assert (i[k1:] == 5.0).all() and (i[:k0] == 5.0).all()
    load = np.array([s[2] for s in seen])
    gone = np.isnan(load)
    assert gone[:, 1].sum() == sc.timing.tick_at(0.04) - sc.timing.tick_at(0.03)
    assert not gone[:, [0, 2, 3]].any()


# ---- runs: the frames, the node's Coulomb count, the summary ---------------------------------


@pytest.fixture(scope="module")
def faulty(tmp_path_factory):
    out = {}
    for name, rows in (("all", (STUCK, DROPOUT, LOAD_DROPOUT, DRIFT)),
                       ("no_drift", (STUCK, DROPOUT, LOAD_DROPOUT))):  # fmt: skip
        sc = _scenario(*rows)
        path = tmp_path_factory.mktemp("sensor_faults") / f"{name}.mcap"
        res = run_in_loop(sc, str(path), interface="virtual", channel=f"sensor-faults-{name}")
        out[name] = (sc, path, res)
    return out


def _frames(path) -> dict[tuple[str, int], dict[int, dict]]:
    """(kind, node) -> tick -> decoded signals, the tick from the Sync before the frame (the
    simulator's Meas and Sense of tick k come before its Sync(k): they are filed under k)."""
    codec = get_codec()
    out: dict[tuple[str, int], dict[int, dict]] = {}
    pending: list = []
    for msg in McapReader(str(path)):
        if msg.is_rx:
            continue
        d = codec.decode(msg)
        if d.kind in ("Meas", "Sense"):
            pending.append(d)
        elif d.kind == "Sync":
            tick = int(d.signals["Tick"])
            for p in pending:
                out.setdefault((p.kind, p.node_id), {})[tick] = dict(p.signals)
            pending = []
    return out


def _soc_measured(path) -> np.ndarray:
    return np.array([r["soc_measured"] for _, _, r in iter_json(str(path), "/sim/truth")])


def test_a_stuck_current_makes_the_coulomb_count_drift_at_its_rate(faulty):
    sc, path, res = faulty["all"]
    k0, k1 = sc.timing.tick_at(0.02), sc.timing.tick_at(0.08)
    sense = _frames(path)[("Sense", 1)]
    assert {sense[k]["PackCurrent"] for k in range(k0, k1)} == {40.0}
    assert sense[k0 - 1]["PackCurrent"] != 40.0 and sense[k1]["PackCurrent"] != 40.0
    est = _soc_measured(path)[:, 0]
    steps = np.diff(est)[k0 + 1 : k1 - 1]  # whole ticks counted at the stuck value
    assert steps == pytest.approx(-40.0 * PERIOD_H / Q_AH, abs=2e-5)  # the Soc frame's grid
    truth = [r for _, _, r in iter_json(str(path), "/sim/truth")]
    err = est - np.array([r["soc"][0] for r in truth])
    i_true = np.mean([r["current"][0] for r in truth[k0:k1]])
    expected = -(40.0 - i_true) * (k1 - k0) * PERIOD_H / Q_AH
    assert err[k1] - err[k0] == pytest.approx(expected, rel=0.05)
    assert res.soc_error["max_abs"] >= abs(expected) * 0.9
    line = soc_error_line(res.soc_error)
    assert "sensor faults (drift, dropout, stuck) on" in line and "BESS-ticks" in line
    assert f"{res.soc_error['max_abs']:.2e}" in line


def test_a_dropout_is_sna_in_its_frame_and_the_node_holds_the_last_value(faulty):
    sc, path, res = faulty["all"]
    k0, k1 = sc.timing.tick_at(0.02), sc.timing.tick_at(0.08)
    frames = _frames(path)
    sense = frames[("Sense", 2)]
    assert all(sense[k]["PackCurrent"] is None for k in range(k0, k1))
    assert all(sense[k]["PackVoltage"] is not None for k in range(k0, k1))  # the other signal
    assert sense[k0 - 1]["PackCurrent"] is not None and sense[k1]["PackCurrent"] is not None
    held = sense[k0 - 1]["PackCurrent"]
    steps = np.diff(_soc_measured(path)[:, 1])[k0 + 1 : k1 - 1]
    assert steps == pytest.approx(-held * PERIOD_H / Q_AH, abs=2e-5)  # counted at the held value
    meas = frames[("Meas", 4)]
    assert all(meas[k]["Load"] is None for k in range(k0, k1))
    assert meas[k1]["Load"] is not None
    drops = res.node_drops  # node side, by reason: an SNA per dropped-out frame
    assert drops[2]["sna_value"] == k1 - k0 and drops[4]["sna_value"] == k1 - k0
    assert res.ticks == sc.timing.n_ticks + 1  # every node kept answering


def test_a_voltage_drift_grows_linearly_and_changes_nothing_else(faulty):
    sc, path, _ = faulty["all"]
    _, clean, _ = faulty["no_drift"]
    k0 = sc.timing.tick_at(0.02)
    drifted, base = _frames(path)[("Sense", 3)], _frames(clean)[("Sense", 3)]
    ticks = sorted(drifted)
    diff = np.array([drifted[k]["PackVoltage"] - base[k]["PackVoltage"] for k in ticks])
    want = np.array([max(k - k0, 0) * 10.0 * PERIOD_H for k in ticks])
    assert np.abs(diff - want).max() <= 1.01e-3  # the 1 mV grid
    assert diff[-1] > 0.25
    # not at rest, the count takes no voltage: the node's estimate is the same as without it
    assert np.array_equal(_soc_measured(path), _soc_measured(clean))


# ---- the bus load estimate counts the sensor frames the run sends -----------------------------


def test_the_summary_bus_load_counts_sense_and_soc_only_when_the_run_sends_them():
    from bus_sim.busload import frame_bits, scenario_load
    from bus_sim.cli.summary import load_line

    with_sensors = loads_scenario(CASE.read_text(), str(CASE))
    off = CASE.read_text().replace("[sensors]\n", "[sensors]\nenabled = false\n")
    without = loads_scenario(off, str(CASE))
    on, plain = scenario_load(with_sensors), scenario_load(without)
    kinds = {t.name for t in on.traffic} - {t.name for t in plain.traffic}
    assert kinds == {"Sense", "Soc"}
    # 4 nodes: Sense and Soc, 8 bytes each, every 100 ms
    assert on.frames_per_s - plain.frames_per_s == pytest.approx(2 * 4 * 10)
    assert on.bits_per_s - plain.bits_per_s == pytest.approx(2 * 4 * 10 * frame_bits(8))
    # per 100 ms: 1 Sync + 4 x (Est, Meas, Cmd, Sense, Soc); per s 4 Diag + 4 Heartbeat
    assert load_line(with_sensors).endswith("(218 frames/s)")
    assert load_line(without).endswith("(138 frames/s)")
