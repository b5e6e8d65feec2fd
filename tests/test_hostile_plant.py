"""The plant enforces its limits (issue 13): each converter clamps its set-point to its rating,
stops discharging at a2 and charging at a1 whatever it is told, and ramps to zero when its Cmd
frames stop for the watchdog time (bus_sim/core/plantguard.py, bus_sim/plant/soc.py)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from bus_sim.cli.summary import guard_lines
from bus_sim.faults import hostile
from bus_sim.mcaplog import iter_json
from bus_sim.plant.soc import PlantParams, clamp_setpoints, step_held, step_limited
from bus_sim.runners import run_in_loop
from dbc.errors import ScenarioError
from hil_scenarios import shipped
from hil_scenarios.loader import loads_scenario


def _scenario(duration_h: float, extra: str = "", timing: str = ""):
    text = re.sub(
        r"duration_h = [0-9.]+", f"duration_h = {duration_h}", shipped("case1").read_text()
    )
    if timing:
        text = text.replace("[timing]\n", f"[timing]\n{timing}\n")
    return loads_scenario(text + "\n" + extra, source=str(shipped("case1")), name="case1_plant")


def _truth(path):
    recs = [rec for _, _, rec in iter_json(str(path), "/sim/truth")]
    return np.array([r["soc"] for r in recs]), np.array([r["power"] for r in recs])


def _events(path, kind):
    return [r for _, _, r in iter_json(str(path), "/sim/events") if r["kind"] == kind]


def test_step_limited_stops_at_a2_and_a1_and_equals_step_held_inside():
    params = PlantParams()
    x = np.array([0.5, 0.1002, 0.1, 0.8998, 0.9, 0.05])
    u = np.array([0.3, 0.3, 0.3, -0.3, -0.3, -0.3])
    dt = 10 / 3600
    new, cut_a2, cut_a1 = step_limited(x, u, dt, params, a1=0.9, a2=0.1)
    free = step_held(x, u, dt, params)
    assert new[0] == free[0] and new[5] == free[5]  # inside the limits: the same step
    assert new[1] == 0.1 and new[2] == 0.1  # crossing a2 ends at a2; at a2: no discharge
    assert new[3] == 0.9 and new[4] == 0.9  # the same at a1 for charging
    assert cut_a2.tolist() == [False, True, True, False, False, False]
    assert cut_a1.tolist() == [False, False, False, True, True, False]
    assert clamp_setpoints(np.array([5.0, -5.0, 0.3]), np.ones(3)).tolist() == [1.0, -1.0, 0.3]


def test_forged_cmd_of_5_per_hour_is_clamped_to_the_rating_and_stops_at_a2(tmp_path):
    """A valid forged Cmd of 5.0/h for node 1 in every tick (it wins the tick: the real Cmd
    repeats its alive counter). Without the limits node 1 went from SoC 0.77 to 0 in 0.42 h;
    now its converter discharges at its rating (1/h) and stops at a2 = 0.1."""
    sc = _scenario(1.0)
    path = tmp_path / "forged.mcap"
    result = run_in_loop(
        sc, str(path), reply_timeout_s=2.0, inject=hostile.make("forged_cmd", sc, start=10)
    )
    soc, power = _truth(path)
    rating = sc.nodes[0].rating
    assert power[10:, 0].max() == rating  # clamped, not 5.0
    assert np.abs(power).max() <= rating
    assert soc[:, 0].min() == pytest.approx(sc.a2, abs=1e-12)  # stopped at a2, not below
    assert (soc >= sc.a2 - 1e-12).all()
    # discharging at its rating from tick 10 on: a2 is reached after (E - a2) / rating hours
    step = rating * sc.timing.period_h
    first = int(np.flatnonzero(soc[:, 0] == sc.a2)[0])
    assert first == 10 + int(np.ceil((soc[10, 0] - sc.a2) / step))
    assert np.allclose(np.diff(soc[10:first, 0]), -step, atol=1e-12)
    assert result.plant["rating"] == 1 and result.plant["a2"] == 1
    assert result.plant_ticks["rating"] == sc.timing.n_ticks + 1 - 10
    clamps = _events(path, "plant_clamp")
    assert [(e["node"], e["detail"]["reason"]) for e in clamps] == [(1, "rating"), (1, "a2")]
    assert clamps[0]["detail"]["requested"] == 5.0 and clamps[0]["detail"]["applied"] == rating
    line = " ".join(guard_lines(result))
    assert "rating clamp 1x" in line and "a2 cut-off 1x" in line


def test_watchdog_ramps_a_silent_converter_to_zero(tmp_path):
    """Node 2's Cmd frames are broken (wrong DLC, dropped by the simulator) from 0.1 h to 0.2 h:
    after watchdog_s = 30 s (3 ticks without an accepted Cmd) its converter ramps its held
    set-point to zero, rating x period / watchdog_s per tick, instead of holding it; its next
    good Cmd ends the trip. Both are events, the trip a count."""
    fault = (
        '[[faults]]\nkind = "wrong_dlc"\nnode = 2\nt_start_h = 0.1\nt_end_h = 0.2\n'
        'dlc = 3\nmessages = ["Cmd"]\n'
    )
    sc = _scenario(0.3, fault, timing="watchdog_s = 30.0")
    path = tmp_path / "wd.mcap"
    result = run_in_loop(sc, str(path), reply_timeout_s=2.0)
    soc, power = _truth(path)
    k0, k1 = 36, 72  # the fault window in ticks
    held = power[k0 - 1, 1]
    assert held > 0
    ramp = sc.nodes[1].rating * 10.0 / 30.0
    # ticks k0, k0+1 hold it; the check of tick k0+2 finds 3 ticks without a Cmd: ramping
    assert power[k0, 1] == power[k0 + 1, 1] == held
    for j in range(k0 + 2, k1):
        assert power[j, 1] == pytest.approx(max(held - ramp * (j - k0 - 1), 0.0), abs=1e-12)
    assert power[k1 - 1, 1] == 0.0
    # the first Cmd after the window resynchronises the alive counter (stale_counter), the
    # next one is taken
    assert power[k1, 1] == 0.0 and power[k1 + 1, 1] > 0
    trips = _events(path, "watchdog")
    assert [(e["node"], e["detail"]["phase"]) for e in trips] == [(2, "start"), (2, "end")]
    assert trips[0]["detail"]["held_setpoint"] == held
    assert result.plant["watchdog"] == 1
    assert "Cmd watchdog trips 1" in " ".join(guard_lines(result))


def test_a_healthy_short_run_trips_nothing(tmp_path):
    sc = _scenario(0.5)
    result = run_in_loop(sc, str(tmp_path / "ok.mcap"), reply_timeout_s=2.0)
    assert not result.plant and not result.foreign_syncs and guard_lines(result) == []


@pytest.mark.parametrize(
    "value, problem",
    [("1.0", "at least the period"), ("1e9", "at most the run"), ('"abc"', "expected a number")],
)
def test_watchdog_s_is_range_checked(value, problem):
    with pytest.raises(ScenarioError) as err:
        _scenario(1.0, timing=f"watchdog_s = {value}")
    assert "timing.watchdog_s" in str(err.value) and problem in str(err.value)
    assert "\n" not in str(err.value)


def test_watchdog_default_is_silence_ticks_periods():
    sc = _scenario(1.0)
    assert sc.timing.cmd_watchdog_s == sc.timing.silence_ticks * sc.timing.period_s == 30.0
