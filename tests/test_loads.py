"""Load-profile evaluation of bus_sim.plant.loads."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bus_sim.plant.loads import LoadSet, evaluate
from hil_scenarios.loader import loads_scenario
from hil_scenarios.model import LoadProfile, NodeSpec

CONST = LoadProfile(kind="constant", value=0.06)
SINE = LoadProfile(kind="sine", offset=0.06, amplitude=0.01, omega=1.0, phase=0.3)
STEPS = LoadProfile(kind="steps", times=(1.0, 4.0, 6.0), values=(0.05, 0.09, 0.07))
PWL = LoadProfile(kind="piecewise_linear", points=((1.0, 0.05), (3.0, 0.09), (5.0, 0.07)))
CSV = LoadProfile(kind="csv", points=((0.0, 0.02), (2.0, 0.04)), source="x.csv")
ALL = [CONST, SINE, STEPS, PWL, CSV]


def test_constant_and_sine() -> None:
    assert evaluate(CONST, 3.0) == 0.06
    assert isinstance(evaluate(CONST, 3.0), float)
    assert evaluate(SINE, 2.0) == pytest.approx(0.06 + 0.01 * np.sin(2.3))


def test_steps_value_k_from_times_k_on() -> None:
    assert evaluate(STEPS, 0.0) == 0.05  # before times[0]: the first value
    assert evaluate(STEPS, 1.0) == 0.05
    assert evaluate(STEPS, 3.999) == 0.05
    assert evaluate(STEPS, 4.0) == 0.09  # the change takes effect at times[1]
    assert evaluate(STEPS, 5.0) == 0.09
    assert evaluate(STEPS, 6.0) == 0.07
    assert evaluate(STEPS, 100.0) == 0.07
    assert not STEPS.continuous and PWL.continuous


def test_piecewise_linear_interpolates_and_holds_ends() -> None:
    assert evaluate(PWL, 0.0) == 0.05
    assert evaluate(PWL, 2.0) == pytest.approx(0.07)
    assert evaluate(PWL, 4.0) == pytest.approx(0.08)
    assert evaluate(PWL, 9.0) == 0.07
    assert evaluate(CSV, 1.0) == pytest.approx(0.03)


@pytest.mark.parametrize("profile", ALL, ids=[p.kind for p in ALL])
def test_vectorised_matches_scalar(profile: LoadProfile) -> None:
    t = np.linspace(-1.0, 8.0, 180)
    vec = evaluate(profile, t)
    assert isinstance(vec, np.ndarray) and vec.shape == t.shape
    assert np.allclose(vec, [evaluate(profile, float(x)) for x in t])
    grid = evaluate(profile, t.reshape(3, -1))
    assert grid.shape == (3, t.size // 3)


def test_loadset_matches_evaluate() -> None:
    nodes = [NodeSpec(id=i + 1, soc0=0.5, k_e=1.0, rating=1.0, load=p) for i, p in enumerate(ALL)]
    ls = LoadSet(nodes)
    assert len(ls) == 5
    for t in (0.0, 1.0, 2.5, 4.0, 6.0, 7.3):
        out = ls(t)
        assert out.shape == (5,)
        assert np.allclose(out, [evaluate(p, t) for p in ALL])
    ts = np.array([0.0, 4.0, 7.0])
    many = ls.evaluate_many(ts)
    assert many.shape == (3, 5)
    assert np.allclose(many[1], ls(4.0))
    assert ls.discontinuities() == [(2, 4.0), (2, 6.0)]


def test_loadset_smooth_only_and_profiles() -> None:
    ls = LoadSet([CONST, SINE])
    assert np.allclose(ls(2.0), [0.06, 0.06 + 0.01 * np.sin(2.3)])
    assert ls.discontinuities() == []


def test_csv_profile_from_a_scenario(tmp_path: Path) -> None:
    (tmp_path / "d.csv").write_text("time_h,load\n0,0.05\n2,0.09\n")
    text = """
[timing]
duration_h = 4.0
period_s = 10.0
[graph]
kind = "line"
[[nodes]]
id = 1
soc0 = 0.8
load = { kind = "csv", file = "d.csv" }
[[nodes]]
id = 2
soc0 = 0.7
load = 0.07
"""
    sc = loads_scenario(text, source=str(tmp_path / "s.toml"))
    ls = LoadSet(sc.nodes)
    assert np.allclose(ls(1.0), [0.07, 0.07])
    assert np.allclose(ls(3.0), [0.09, 0.07])
