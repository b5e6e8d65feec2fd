"""Sensors and the node's own SoC (issue 29): ``[sensors]``, the Sense and Soc frames, the
node's estimator (bms_node/soc_estimator.py), ``soc_measured`` in /sim/truth and the summary."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bms_node.soc_estimator import SocEstimator, SocEstimatorConfig
from bus_sim.cli.summary import soc_error_line
from bus_sim.logs.log_trace import load_run
from bus_sim.mcaplog import iter_json
from bus_sim.runners import run_in_loop
from dbc.errors import ScenarioError
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario, loads_scenario
from hil_scenarios.variants import cut_duration

CASE = shipped("case1_battery")


def _text(extra: str = "", sensors: str = "[sensors]\nseed = 3\n") -> str:
    text = CASE.read_text()
    head, _, tail = text.partition("\n[sensors]\n")
    tail = tail[tail.index("[estimator]") :]
    return head + "\n" + sensors + "\n" + extra + tail


def test_case1_battery_has_sensors_and_the_ideal_plant_refuses_them():
    s = load_scenario(CASE)
    assert s.sensors is not None and s.sensors.current_offset_a == 0.05
    ideal = shipped("case1").read_text() + "\n[sensors]\n"
    with pytest.raises(ScenarioError, match=r"sensors.*physical plant"):
        loads_scenario(ideal)


@pytest.mark.parametrize(
    "line, field",
    [
        ("voltage_noise_v = -1", "sensors.voltage_noise_v"),
        ("current_offset_a = 1e9", "sensors.current_offset_a"),
        ("rest_s = 'long'", "sensors.rest_s"),
        ("colour = 1", "sensors"),
        ("enabled = 1", "sensors.enabled"),
    ],
)
def test_bad_sensor_fields_are_one_line_naming_the_field(line, field):
    with pytest.raises(ScenarioError) as exc:
        loads_scenario(_text(sensors=f"[sensors]\n{line}\n"))
    text = str(exc.value)
    assert field in text and "\n" not in text


def test_a_pack_above_the_classic_sense_range_is_refused():
    text = _text().replace("n_series = 14", "n_series = 40")
    text = text.replace("[estimator]", '[security]\nprofile = "classic"\n\n[estimator]', 1)
    with pytest.raises(ScenarioError, match="131.07 V"):
        loads_scenario(text)


def _config(**kw) -> SocEstimatorConfig:
    base = dict(q_ah=100.0, eta_charge=0.99, ocv_soc=(0.0, 1.0), ocv_v=(42.0, 56.0))
    return SocEstimatorConfig(**{**base, **kw})  # type: ignore[arg-type]


def test_estimator_counts_coulombs_and_corrects_from_the_ocv_at_rest():
    est = SocEstimator(_config(rest_current_a=0.5, rest_s=60.0))
    assert est.update(49.0, 0.0, 0.0) == pytest.approx(0.5) and est.rest  # from the OCV
    est.update(49.0, 10.0, 3600.0)  # 10 A for 1 h: 10 Ah of 100
    assert est.soc == pytest.approx(0.4) and not est.rest
    est.update(49.0, -10.0, 3600.0)  # charging, eta 0.99
    assert est.soc == pytest.approx(0.4 + 0.099)
    est.update(49.7, 0.1, 30.0)  # at rest 30 s: still counting
    assert not est.rest
    est.update(49.7, 0.1, 30.0)  # 60 s at rest: the OCV of 49.7 V is SoC 0.55
    assert est.rest and est.soc == pytest.approx(0.55)
    biased = SocEstimator(_config(bias_a=0.2, rest_current_a=0.0))  # (no rest)
    biased.update(49.0, 0.0, 0.0)
    biased.update(49.0, 0.2, 3600.0)  # only the calibrated bias flowed: no change
    assert biased.soc == pytest.approx(0.5)


def test_estimator_inverts_a_flat_or_clipped_ocv_table():
    est = SocEstimator(_config(ocv_soc=(0.0, 0.5, 1.0), ocv_v=(40.0, 50.0, 50.0)))
    assert est.from_ocv(30.0) == 0.0 and est.from_ocv(45.0) == pytest.approx(0.25)
    assert est.from_ocv(50.0) == 0.5 and est.from_ocv(60.0) == 0.5  # a flat top: its lowest


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    scenario = cut_duration(load_scenario(CASE), 0.05)
    path = tmp_path_factory.mktemp("sensors") / "case1_battery.mcap"
    result = run_in_loop(scenario, str(path), interface="virtual", channel="sensors-short")
    return scenario, path, result


def test_the_run_sends_sense_and_soc_frames_and_logs_soc_measured(short_run):
    scenario, path, result = short_run
    ticks = result.ticks
    n = len(scenario.nodes)
    assert result.frame_counts["Sense"] == result.frame_counts["Soc"] == ticks * n
    recs = [rec for _, _, rec in iter_json(str(path), "/sim/truth")]
    assert len(recs) == ticks and all(len(r["soc_measured"]) == n for r in recs)
    err = np.array([np.subtract(r["soc_measured"], r["soc"]) for r in recs])
    assert np.abs(err).max() == pytest.approx(result.soc_error["max_abs"])
    assert 0 < result.soc_error["max_abs"] < 5e-3  # OCV start, noise, a 0.05 A bias
    line = soc_error_line(result.soc_error)
    assert line.startswith("SoC estimate (soc_measured - soc") and "final 1:" in line
    # the metrics take the true SoC (Meas carries SNA)
    run = load_run(str(path))
    assert np.allclose(run.trace.soc[:, 0], [r["soc"][0] for r in recs][: run.trace.soc.shape[0]])


def test_sense_frames_carry_the_truth_within_noise_and_grid(short_run):
    scenario, path, _ = short_run
    from dbc.codec import get_codec

    codec = get_codec()
    truth = {r["tick"]: r for _, _, r in iter_json(str(path), "/sim/truth")}
    volts = []
    from bus_sim.mcaplog import McapReader

    tick = -1
    for msg in McapReader(str(path)):
        d = codec.decode(msg)
        if d.kind == "Sync":
            tick = int(d.signals["Tick"])
        if d.kind == "Sense" and tick >= 1:
            v = d.signals["PackVoltage"]
            assert round(v * 1000) == pytest.approx(v * 1000, abs=1e-6)  # the 1 mV grid
            volts.append(v - truth[tick]["voltage"][d.node_id - 1])
    # Sense(k) comes before Sync(k): its voltage is the pack's with tick k-1's set-point; the
    # truth of tick k-1 is over its first sub-step: within a few tens of mV of each other
    assert len(volts) > 10 and np.abs(volts).max() < 0.1


def test_without_sensors_meas_keeps_the_true_soc_and_no_sensor_frames():
    scenario = cut_duration(load_scenario(CASE), 0.01)
    scenario = dataclasses.replace(scenario, sensors=None)
    result = run_in_loop(scenario, None, interface="virtual", channel="sensors-off")
    assert "Sense" not in result.frame_counts and "Soc" not in result.frame_counts
    assert result.soc_error is None


def test_the_log_dbc_lists_the_sensor_frames_only_when_the_run_uses_them():
    from dbc.generate import render
    from dbc.layout import SENSOR_KINDS

    with_them = render([1, 2])
    without = render([1, 2], skip=SENSOR_KINDS)
    assert "Sense_1" in with_them and "Soc_2" in with_them
    assert "Sense_1" not in without and "Soc_" not in without
