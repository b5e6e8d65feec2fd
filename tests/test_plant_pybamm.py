"""Cross-check of the Thevenin plant against PyBaMM's equivalent-circuit (Thevenin) model.

One cell of the shipped ``ecm_example`` set (hil_scenarios/plant_sets.py) at its fixed 25 degC,
the same tables given to both (OCV, R0, R1, C1 as functions of SoC), a 1 h constant-power
discharge of 185 W (0.5/h of 100 Ah x 3.7 V) from SoC 0.9: our plant stepped by the engine's
loop (bus_sim/core/plantrun.py: 10 s ticks of 10 sub-steps) and PyBaMM's model in its "power"
operating mode solved by its IDAKLU solver agree, sampled every minute: voltage within 5 mV,
SoC within 1e-4. PyBaMM is the ``test`` extra's pinned ``pybamm``; without it the test skips.
"""

from __future__ import annotations

import os
import re

import numpy as np
import pytest

from bus_sim.core.plantguard import PlantGuard
from bus_sim.core.plantrun import PlantRun
from hil_scenarios import shipped
from hil_scenarios.loader import loads_scenario
from hil_scenarios.plant_sets import ECM_EXAMPLE


def _import_pybamm():
    """PyBaMM, imported in the test (about 1.9 s: collection, on every xdist worker, stays
    cheap), its telemetry off."""
    os.environ.setdefault("PYBAMM_DISABLE_TELEMETRY", "true")
    return pytest.importorskip(
        "pybamm", reason="PyBaMM is not installed (pip install -e '.[test]')"
    )


POWER_W = 185.0
SOC0 = 0.9
SAMPLES_S = np.arange(0.0, 3601.0, 60.0)


def _ours() -> tuple[np.ndarray, np.ndarray]:
    text = shipped("case1").read_text()
    text = re.sub(r"duration_h = [0-9.]+", "duration_h = 1.0", text)
    text = re.sub(r"soc0 = [0-9.]+", "soc0 = 0.5", text)
    text += '\n[plant]\nmodel = "thevenin"\nn_series = 1\nv_nom = 3.7\nsubsteps = 10\n'
    scenario = loads_scenario(text, source="pybamm_check.toml")
    plant = PlantRun(scenario, PlantGuard(scenario, lambda *a, **k: None))
    plant.x[:, 0] = SOC0
    u = np.full(scenario.n, POWER_W / (100.0 * 3.7))  # 1/h
    dt = scenario.timing.period_h
    per_sample = int(round(60.0 / scenario.timing.period_s))
    volts, socs = [], []
    for k in range(scenario.timing.n_ticks + 1):
        if k % per_sample == 0:
            volts.append(plant.output(k * dt, u).voltage[0])
            socs.append(plant.soc[0])
        plant.advance(u, dt, k * dt)
    return np.array(volts), np.array(socs)


def _interpolant(pybamm, table: dict, name: str):
    soc, values = np.array(table["soc"]), np.array(table["values"])
    return lambda temperature, current, s: pybamm.Interpolant(soc, values, s, name)


def _pybamm(pybamm) -> tuple[np.ndarray, np.ndarray]:
    ocv = ECM_EXAMPLE["ocv"]
    branch = ECM_EXAMPLE["rc"][0]
    values = pybamm.ParameterValues("ECM_Example")
    values.update(
        {
            "Open-circuit voltage [V]": lambda s: pybamm.Interpolant(
                np.array(ocv["soc"]), np.array(ocv["values"]), s, "ocv"
            ),
            "R0 [Ohm]": _interpolant(pybamm, ECM_EXAMPLE["r0"], "r0"),
            "R1 [Ohm]": _interpolant(pybamm, branch["r"], "r1"),
            "C1 [F]": _interpolant(pybamm, branch["c"], "c1"),
            "Initial SoC": SOC0,
            "Power function [W]": POWER_W,
        },
        check_already_exists=False,
    )
    model = pybamm.equivalent_circuit.Thevenin(options={"operating mode": "power"})
    solver = pybamm.IDAKLUSolver(rtol=1e-9, atol=1e-9)
    sim = pybamm.Simulation(model, parameter_values=values, solver=solver)
    sol = sim.solve(t_eval=[0.0, 3600.0], t_interp=SAMPLES_S)
    return sol["Voltage [V]"].entries, sol["SoC"].entries


def test_thevenin_agrees_with_pybamm_on_a_constant_power_discharge():
    pybamm = _import_pybamm()
    v_ours, soc_ours = _ours()
    v_ref, soc_ref = _pybamm(pybamm)
    assert v_ours.shape == v_ref.shape == SAMPLES_S.shape
    dv = np.max(np.abs(v_ours - v_ref))
    dsoc = np.max(np.abs(soc_ours - soc_ref))
    print(f"PyBaMM agreement: max |dV| = {dv * 1e3:.3f} mV, max |dSoC| = {dsoc:.2e}")
    assert soc_ref[-1] < SOC0 - 0.4  # a real discharge (about 0.49 of the cell)
    assert dv < 5e-3
    assert dsoc < 1e-4
