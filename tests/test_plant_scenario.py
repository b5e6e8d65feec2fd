"""``[plant]`` in a scenario (hil_scenarios/plant.py): the model registry and its one-line errors
(exit code 2), a user's model through the ``bess_hil.plant`` entry points, and the modes that
refuse a physical plant in one line (the reference runner) or take it (rerun)."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
from importlib import metadata
from types import SimpleNamespace

import numpy as np
import pytest

from bus_sim.core.plantguard import PlantGuard
from bus_sim.core.plantrun import PlantRun
from dbc.errors import ScenarioError
from hil_scenarios import plant as plant_mod
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario, loads_scenario
from hil_scenarios.plant_decl import PlantModelDecl, PlantRow


def _text(extra: str, hours: float = 0.1) -> str:
    text = re.sub(r"duration_h = [0-9.]+", f"duration_h = {hours}", shipped("case1").read_text())
    return text + extra


@pytest.mark.parametrize(
    ("extra", "field", "reason"),
    [
        ('[plant]\nmodel = "thevnin"\n', "plant.model", "did you mean 'thevenin'"),
        ('[plant]\nmodel = "thevenin"\nr1 = 0.1\n', "plant.r1", "unknown key 'r1'"),
        ('[plant]\nmodel = "thevenin"\nr0 = -0.1\n', "plant.r0", "must be at least 0"),
        ('[plant]\nmodel = "ideal"\nr0 = 0.1\n', "plant.r0", "takes no parameters"),
        ('[plant]\nmodel = "thevenin"\nrc = [{ r = 1 }, { r = 1, c = 1 }, { r = 1, c = 1 }]\n',
         "plant.rc", "at most 2 RC branches"),
        ('[plant]\nmodel = "thevenin"\ntemperature_c = 40\n', "plant.temperature_c",
         "the ecm_example tables hold 25 degC"),
        ('[plant]\nmodel = "thevenin"\n[plant.converter]\ntau_s = -1\n', "plant.converter.tau_s",
         "outside"),
        ('[plant]\nmodel = "thevenin"\nocv = { soc = [0.5, 0.2], values = [3, 4] }\n',
         "plant.ocv.soc[1]", "increase strictly"),
    ],
)  # fmt: skip
def test_a_bad_plant_field_is_one_line_naming_it(extra, field, reason):
    with pytest.raises(ScenarioError) as err:
        loads_scenario(_text(extra), source="bad.toml")
    text = str(err.value)
    assert "\n" not in text and f"bad.toml: {field}: " in text and reason in text, text


def test_a_node_override_is_checked_and_named_by_its_node():
    text = _text('\n[plant]\nmodel = "thevenin"\nn_series = 14\n')
    s = loads_scenario(text.replace("id = 3\n", "id = 3\nplant = { v_nom = 40.0 }\n"), "x.toml")
    assert [p.v_nom for p in s.plant.params] == pytest.approx([51.8, 51.8, 40.0, 51.8])
    with pytest.raises(ScenarioError, match=r"nodes\[2\]\.plant\.substeps: unknown key"):
        loads_scenario(text.replace("id = 3\n", "id = 3\nplant = { substeps = 2 }\n"), "x.toml")


def test_the_command_line_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(_text('\n[plant]\nmodel = "thevenin"\nv_min = 4.3\n'))
    out = subprocess.run(
        [sys.executable, "-m", "bus_sim", "run", str(bad), "-o", str(tmp_path / "x.mcap")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "plant.v_min: v_min = 4.3 V must be below v_max" in lines[0]


def test_the_reference_runner_refuses_a_physical_plant_in_one_line():
    out = subprocess.run(
        [sys.executable, "-m", "bus_sim", "simulate", str(shipped("case1_battery"))],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0
    assert "runs the ideal plant only" in out.stderr


def test_shipped_scenarios_load_and_case1_battery_is_thevenin():
    assert load_scenario(shipped("case1")).plant.model == "ideal"
    assert not load_scenario(shipped("case1")).plant.physical
    s = load_scenario(shipped("case1_battery"))
    assert s.plant.model == "thevenin" and s.plant.physical
    p = s.plant.params[0]
    assert (p.n_series, p.q_ah, p.converter.tau_s) == (14, 100.0, 5.0)
    assert p.energy_wh == pytest.approx(5180.0)


# ---- a user's plant model through the bess_hil.plant entry points --------------------------


@dataclasses.dataclass(frozen=True)
class _Scaled:
    gain: float
    h_h: float = 0.0


def _parse(row: PlantRow) -> float:
    gain = row.ctx.number(row.table.get("gain", 1.0), row.field("gain"))
    if gain <= 0:
        row.ctx.fail(row.field("gain"), f"gain = {gain:g} must be positive")
    return gain


def _user_model():
    """dE/dt = -gain P: the smallest model of the protocol (bus_sim/plant/models/)."""
    from bus_sim.plant.models.output import PlantOutput

    def params(spec, scenario):
        return _Scaled(np.array(spec.params), scenario.timing.period_h)

    def step(t, x, u, p):
        new = x[:, 0] - p.gain * u * p.h_h
        return new.reshape(-1, 1), PlantOutput(soc=x[:, 0], delivered=np.asarray(u))

    return SimpleNamespace(
        declaration=PlantModelDecl("scaled", keys=("gain",), parse=_parse),
        params=params,
        with_step=lambda p, h_h: dataclasses.replace(p, h_h=h_h),
        substeps=lambda p: 1,
        initial=lambda p, soc0: np.asarray(soc0, dtype=float).reshape(-1, 1),
        step=step,
        update=lambda t, x, u, p: step(t, x, u, p)[0],
        output=lambda t, x, u, p: step(t, x, u, p)[1],
    )


def test_a_user_model_from_an_entry_point_runs_in_the_engine_loop(monkeypatch):
    model = _user_model()
    ep = SimpleNamespace(name="scaled", value="tests:scaled", load=lambda: model)
    monkeypatch.setattr(plant_mod, "_entry_points_read", False)
    monkeypatch.setattr(
        plant_mod.metadata, "entry_points",
        lambda group: [ep] if group == plant_mod.ENTRY_POINT_GROUP else metadata.entry_points(group=group),
    )  # fmt: skip
    monkeypatch.setattr(plant_mod, "MODELS", plant_mod.Registry("plant model"))
    for decl in (plant_mod.PlantModelDecl("ideal", ideal=True), plant_mod.THEVENIN):
        plant_mod.MODELS.register(decl)
    monkeypatch.setattr(plant_mod, "_USER", {})
    with pytest.raises(ScenarioError, match=r"plant\.gain: gain = -1 must be positive"):
        loads_scenario(_text('\n[plant]\nmodel = "scaled"\ngain = -1\n'), "u.toml")
    s = loads_scenario(_text('\n[plant]\nmodel = "scaled"\ngain = 2.0\n'), "u.toml")
    assert s.plant.model == "scaled" and s.plant.physical
    run = PlantRun(s, PlantGuard(s, lambda *a, **k: None))
    run.advance(np.full(4, 0.1), s.timing.period_h, 0.0)
    soc0 = np.array([n.soc0 for n in s.nodes])
    assert run.soc == pytest.approx(soc0 - 2.0 * 0.1 * s.timing.period_h, abs=1e-15)


def test_rerun_of_a_thevenin_log_is_identical(tmp_path):
    from bus_sim.analysis.rerun import rerun_log
    from bus_sim.runners import run_in_loop

    s = loads_scenario(_text('\n[plant]\nmodel = "thevenin"\nn_series = 14\n'), "t.toml")
    log = tmp_path / "t.mcap"
    run_in_loop(s, str(log), interface="virtual", channel="plant-rerun")
    result = rerun_log(str(log))
    assert result.difference is None and result.ticks == 37, result
    assert sum(result.compared.values()) > 0
