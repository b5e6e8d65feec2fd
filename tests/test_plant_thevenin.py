"""The Thevenin plant (bus_sim/plant/models/thevenin.py): it reduces to the ideal plant, its
terminal voltage sits on the right side of OCV - sum v_RC for the sign of the current, it
derates (with an event) where no root exists, and its log carries voltage, OCV and current."""

from __future__ import annotations

import re

import numpy as np
import pytest

from bus_sim.core.plantguard import PlantGuard
from bus_sim.core.plantrun import PlantRun
from bus_sim.mcaplog import iter_json
from bus_sim.plant.models import thevenin
from bus_sim.runners import run_in_loop
from hil_scenarios import shipped
from hil_scenarios.loader import loads_scenario

#: The Thevenin plant with nothing physical left: R0 = R1 = 0, OCV flat at V_nom, unit
#: efficiency, no converter lag or ramp.
REDUCED = """
[plant]
model = "thevenin"
n_series = 14
v_nom = 51.8
ocv = 3.7
r0 = 0.0
rc = [{ r = 0.0, c = 50000.0 }]
eta_charge = 1.0
"""

#: case1_battery's packs (hil_scenarios/case1_battery.toml).
PACK = """
[plant]
model = "thevenin"
n_series = 14
eta_charge = 0.99
[plant.converter]
tau_s = 5.0
ramp_w_per_s = 500.0
"""


def _case1(extra: str = "", hours: float = 0.2, name: str = "plant"):
    text = re.sub(r"duration_h = [0-9.]+", f"duration_h = {hours}", shipped("case1").read_text())
    return loads_scenario(text + extra, source=str(shipped("case1")), name=name)


def _truth(path) -> list[dict]:
    return [rec for _, _, rec in iter_json(str(path), "/sim/truth")]


def _run(scenario, path):
    result = run_in_loop(scenario, str(path), interface="virtual", channel=f"plant-{path.stem}")
    assert result.timeouts == 0
    return _truth(path)


def test_the_reduced_thevenin_plant_is_the_ideal_plant(tmp_path):
    """Case 1 on the bus (0.2 h): the truth of the reduced Thevenin plant equals the ideal
    plant's to 1e-12 at every tick and node (SoC and set-points), and its current is P Q."""
    ideal = _run(_case1(), tmp_path / "ideal.mcap")
    reduced = _run(_case1(REDUCED), tmp_path / "reduced.mcap")
    assert len(ideal) == len(reduced) == 73
    for a, b in zip(ideal, reduced):
        assert np.max(np.abs(np.subtract(a["soc"], b["soc"]))) <= 1e-12
        assert np.max(np.abs(np.subtract(a["power"], b["power"]))) <= 1e-12
        assert "voltage" not in a and "voltage" in b
        assert np.allclose(b["current"], np.multiply(b["power"], 100.0), rtol=1e-12, atol=1e-12)
        assert np.allclose(b["voltage"], 51.8, rtol=1e-12)
    assert ideal[-1]["soc"][0] < ideal[0]["soc"][0] - 0.01  # the run moved


def test_the_physical_plant_truth_has_voltage_ocv_current(tmp_path):
    recs = _run(_case1(PACK), tmp_path / "battery.mcap")
    last = recs[-1]
    assert set(last) >= {"voltage", "ocv", "current", "delivered", "tracking_error"}
    v, ocv, i = (np.array(last[k]) for k in ("voltage", "ocv", "current"))
    assert np.all(i > 0) and np.all(v < ocv)  # discharging: below the open-circuit voltage
    assert np.all((40.0 < v) & (v < 60.0))  # 14 cells of 3.2 .. 4.2 V


def _run_plant(scenario, setpoints: np.ndarray):
    """Step the scenario's plant over ticks with the given set-points (ticks x nodes),
    checking every sub-step; returns the events emitted."""
    events: list[tuple] = []
    guard = PlantGuard(scenario, lambda kind, node=None, **d: events.append((kind, node, d)))
    plant = PlantRun(scenario, guard)
    p = plant._params(scenario.timing.period_h / plant.n_sub)
    checked = 0
    for k, u in enumerate(setpoints):
        x = plant.x
        for _ in range(plant.n_sub):
            x_next, out = thevenin.step(0.0, x, u, p)
            e_v = out.ocv - x[:, thevenin.V1] - x[:, thevenin.V2]
            drop = out.voltage - e_v  # = -R0 I
            moving = np.abs(out.current) > 1e-9
            # the terminal voltage is below E_v on discharge, above it on charge
            assert np.all(np.sign(drop[moving]) == -np.sign(out.current[moving])), (k, drop)
            checked += int(moving.sum())
            x = x_next
        plant.advance(u, scenario.timing.period_h, k * scenario.timing.period_h)
        assert np.allclose(plant.x, x)
    return events, checked


def test_terminal_voltage_is_on_the_side_of_the_current_at_every_sub_step():
    scenario = _case1(PACK)
    ticks = 120
    t = np.arange(ticks)[:, None]
    # discharge, charge, and back, differently per node (sign changes inside the run)
    u = 0.5 * np.sin(2 * np.pi * t / 40 + np.arange(4)[None, :])
    events, checked = _run_plant(scenario, u)
    assert checked > 4 * ticks * 9
    assert not [e for e in events if e[0] == "plant_derate"]


def test_no_root_derates_and_logs_an_event():
    """A set-point above the pack's maximum power E_v^2 / (4 R0): the plant delivers that
    maximum (I = E_v / (2 R0)) and the guard emits one plant_derate event per BESS."""
    scenario = _case1('\n[plant]\nmodel = "thevenin"\nr0 = 0.05\ni_max = 1e6\nv_min = 0.1\n')
    plant_p = thevenin.params(scenario.plant, scenario)
    x = thevenin.initial(plant_p, np.array([0.8, 0.7, 0.6, 0.5]))
    u = np.full(4, 0.9)  # 0.9/h x 100 Ah x 3.7 V = 333 W > about 3.9^2 / 0.2 = 76 W
    _, out = thevenin.step(0.0, x, u, plant_p)
    assert out.limits["no_root"].all()
    assert np.allclose(out.current, out.ocv / (2 * 0.05))
    events, _ = _run_plant(scenario, np.tile(u, (3, 1)))
    derates = [e for e in events if e[0] == "plant_derate"]
    assert sorted(e[1] for e in derates) == [1, 2, 3, 4]  # an onset each, not one per tick
    assert {e[2]["reason"] for e in derates} <= {"no_root", "v_min"}


@pytest.mark.parametrize("setpoint", [2.5, -2.5])
def test_the_current_limit_binds_both_ways(setpoint):
    scenario = _case1('\n[plant]\nmodel = "thevenin"\ni_max = 150\n')
    p = thevenin.params(scenario.plant, scenario)
    x = thevenin.initial(p, np.array([0.5, 0.5, 0.5, 0.5]))
    _, out = thevenin.step(0.0, x, np.full(4, setpoint), p)
    assert out.limits["i_max"].all()
    assert np.allclose(np.abs(out.current), 150.0)
