"""The lone node's scalar step (bms_node/lone.py) is the batched kernel's, bit for bit.

Every shipped scenario (and each estimator it compares) is cut short and run in lockstep with
ideal delivery; every step a node integrates is integrated again by both a ``SyncBatch`` of one
(the kernel) and :class:`bms_node.lone.LoneStep`, from copies of the same inputs, and every
result must be the same double: new z, largest |xi|, escapes, non-finite flags, re-opened
funnels. Random steps reach what the scenarios do not (re-opened and widened funnels, escapes,
the resilient rule in event mode, NaN and signed zeros). The comparison must notice one
changed operation in the generated sub-step loop: three such perturbations are made and each
must be caught.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import random
import struct

import numpy as np
import pytest

import bms_node.lone as lone
import bms_node.lone_code as lone_code
from bms_node.allocation import allocate, allocate_one, mode_of, mode_one
from bms_node.batch import KernelSpec, NeighbourState, SyncBatch, SyncStep
from bms_node.estimators import LinearEstimator, PPCEstimator, PrescribedTimeEstimator
from bms_node.node import BmsNode
from bus_sim.runners.ideal import run_ideal
from hil_scenarios import SCENARIO_DIR
from hil_scenarios.loader import load_scenario

TICKS = 12  # per scenario cut: the first ticks (funnels widest, neighbours joining) and on
SCENARIOS = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def _bits(x):
    """Floats as their bit patterns (so -0.0 != 0.0 and NaN == NaN), recursively."""
    if isinstance(x, float):
        return struct.pack("<d", x)
    if isinstance(x, (list, tuple)):
        return tuple(_bits(v) for v in x)
    return x


def _result(step: SyncStep) -> tuple:
    return _bits(
        (
            step.z_power,
            step.z_soc,
            step.max_xi,
            [tuple(e) for e in step.escapes],
            step.nonfinite,
            [(j, nb.widen_power, nb.widen_soc) for j, nb in step.active],
        )
    )


def _kernel(spec: KernelSpec, step: SyncStep) -> tuple:
    batch = SyncBatch(spec)
    batch.add(step)
    batch.run()
    return _result(step)


def _scalar(spec: KernelSpec, step: SyncStep) -> tuple:
    lone.LoneStep(spec)(step)
    return _result(step)


def mismatches(cases: list[tuple[KernelSpec, SyncStep]]) -> int:
    """How many of ``cases`` the two steps integrate differently (each from its own copy)."""
    return sum(
        _kernel(spec, copy.deepcopy(step)) != _scalar(spec, copy.deepcopy(step))
        for spec, step in cases
    )


def captured(name: str, kind: str, monkeypatch) -> list[tuple[KernelSpec, SyncStep]]:
    """Every step the nodes of scenario ``name`` (estimator ``kind``) integrate in its first
    :data:`TICKS` ticks, as (spec, copy of the step before integration)."""
    out: list[tuple[KernelSpec, SyncStep]] = []
    integrate = BmsNode.integrate

    def record(node: BmsNode, step: SyncStep) -> None:
        out.append((node.kernel, copy.deepcopy(step)))
        integrate(node, step)

    with monkeypatch.context() as m:
        m.setattr(BmsNode, "integrate", record)
        scenario = load_scenario(SCENARIO_DIR / f"{name}.toml")
        if getattr(scenario, "sensors", None) is not None:
            # the ideal runner sends no Sense frames: the nodes take Meas's SoC (the step is
            # the same arithmetic whatever SoC it integrates)
            scenario = dataclasses.replace(scenario, sensors=None)
        run_ideal(scenario, "single", kind, ticks=TICKS)
    return out


def _kinds(name: str) -> list[str]:
    est = load_scenario(SCENARIO_DIR / f"{name}.toml").estimator
    return [est.kind, *getattr(est, "compare", ())]


@pytest.mark.parametrize("name", SCENARIOS)
def test_the_scalar_step_is_the_kernel_bit_for_bit_in_every_shipped_scenario(name, monkeypatch):
    for kind in _kinds(name):
        cases = captured(name, kind, monkeypatch)
        assert cases, (name, kind)
        assert all(lone.supports(spec) for spec, _ in cases), (name, kind)
        assert mismatches(cases) == 0, (name, kind)


def _estimators(kind: str, rng: random.Random):
    if kind == "ppc":
        return tuple(
            PPCEstimator(
                k=rng.choice([3e-3, 0.05]),
                k_r=5.0,
                rho0=rng.uniform(0.01, 0.5),
                rho_inf=0.005,
                lam=rng.choice([2.0, 0.0]),
            )
            for _ in range(2)
        )
    if kind == "linear":
        return LinearEstimator(k=1.0, k_r=5.0), LinearEstimator(k=0.5, k_r=2.0)
    pt = PrescribedTimeEstimator(alpha=1.0, beta=0.01, t_p=1.0, h=1.0, mu_max=20.0, substeps=1)
    return pt, pt


def random_cases(seed: int, n: int) -> list[tuple[KernelSpec, SyncStep]]:
    """Steps of random specs and states: wide and widened funnels, escapes, own last-sent
    values, trimmed edges, neighbour values far off, equal (a zero difference) or NaN."""
    rng = random.Random(seed)
    out = []
    for i in range(n):
        kind = ("ppc", "ppc", "linear", "prescribed_time")[i % 4]
        est = _estimators(kind, rng)
        substeps = rng.choice([1, 3, 20])
        spec = KernelSpec(est, (substeps, substeps), rng.random() < 0.7, rng.choice([0, 1]),
                          rng.random() < 0.4)  # fmt: skip
        t0 = rng.choice([0.0, rng.uniform(0.0, 3.0)])
        x_p, x_e = rng.uniform(-0.1, 0.1), rng.uniform(0.1, 0.9)
        active = []
        for j in range(rng.randint(0, 5)):
            nb = NeighbourState(
                power=x_p + rng.choice([0.0, rng.gauss(0, 0.02), rng.gauss(0, 2.0)]),
                soc=x_e + rng.choice([-0.0, rng.gauss(0, 0.05), rng.gauss(0, 1.0)]),
            )
            if rng.random() < 0.3:
                nb.widen_power = (rng.uniform(0.0, 0.3), rng.uniform(0.0, t0 + 0.5))
            if rng.random() < 0.3:
                nb.widen_soc = (rng.uniform(0.0, 0.3), t0)
            if rng.random() < 0.03:
                nb.power = math.nan
            active.append((j + 2, nb))
        step = SyncStep(
            tick=1, active=active, integrate=True, t0=t0, dt=rng.choice([10 / 3600, 0.05]),
            z_power=rng.gauss(0, 0.01), z_soc=rng.gauss(0, 0.01), x_power=x_p, x_soc=x_e,
            own=(x_p + rng.gauss(0, 0.01), x_e + rng.gauss(0, 0.01)),
        )  # fmt: skip
        out.append((spec, step))
    return out


def test_the_scalar_step_is_the_kernel_bit_for_bit_on_random_steps():
    cases = random_cases(27, 400)
    reopened = escaped = nonfinite = 0
    for spec, step in cases:
        after = copy.deepcopy(step)
        result = _kernel(spec, after)
        escaped += result[3] != ()
        nonfinite += result[4] != _bits((False, False))
        reopened += any(
            _bits((a.widen_power, a.widen_soc)) != _bits((b.widen_power, b.widen_soc))
            for (_, a), (_, b) in zip(step.active, after.active)
        )
    # the random cases reach the rare branches: escapes, re-opened funnels, a non-finite z
    assert escaped > 20 and reopened > 10 and nonfinite > 0, (escaped, reopened, nonfinite)
    assert mismatches(cases) == 0


PERTURBATIONS = {
    # the edge terms summed in another order
    "order": ("tp += a0 * (kp / fp) / (1.0 - x0 * x0)\n", None),
    # k / rho applied in two steps instead of as one factor
    "association": ("a0 * (kp / fp) / (1.0 - x0 * x0)", "a0 * kp / fp / (1.0 - x0 * x0)"),
    # the leak and the coupling multiplied out
    "distribution": ("zp = zp + h * (nkp * zp - tp)", "zp = zp + h * nkp * zp - h * tp"),
}


@pytest.mark.parametrize("which", sorted(PERTURBATIONS))
def test_one_changed_operation_is_caught(which, monkeypatch):
    old, new = PERTURBATIONS[which]
    source = lone_code.source

    def perturbed(*key) -> str:
        text = source(*key)
        if old not in text:
            return text
        if new is not None:
            return text.replace(old, new)
        # "order": move the first power edge's term after the last one of the channel
        lines = text.splitlines(keepends=True)
        first = next(i for i, line in enumerate(lines) if line.strip() == old.strip())
        last = max(i for i, line in enumerate(lines) if line.lstrip().startswith("tp += "))
        moved = lines.pop(first)
        lines.insert(last, moved)
        return "".join(lines)

    monkeypatch.setattr(lone_code, "source", perturbed)
    monkeypatch.setattr(lone_code, "_loops", {})
    cases = captured("case4", "ppc", monkeypatch)
    assert mismatches(cases) > 0


def test_the_allocation_of_one_node_is_the_vectorised_one_bit_for_bit():
    rng = np.random.default_rng(5)
    n = 2000
    phat = rng.choice([-1.0, 1.0], n) * rng.uniform(0, 0.3, n)
    phat[:20] = 0.0
    phat[20:30] = -0.0
    ehat = rng.uniform(0.05, 0.95, n)
    ehat[30:40] = 0.1 + rng.uniform(-1e-4, 1e-4, 10)  # at the denominator guard
    ehat[40] = math.nan
    soc = rng.uniform(0.0, 1.0, n)
    soc[50:60] = 0.1  # no headroom
    rating = rng.uniform(0.05, 0.5, n)
    vector = allocate(phat, ehat, soc, 0.9, 0.1, rating).tolist()
    one = [allocate_one(*v, 0.9, 0.1, r) for v, r in zip(zip(phat, ehat, soc), rating)]
    assert _bits(one) == _bits(vector)
    assert [mode_one(p) for p in one] == mode_of(np.array(vector)).tolist()


def test_bess_hil_node_offers_the_node_s_steps():
    from bms_node.node import STEPS
    from bus_sim.cli.node_cmd import STEPS as OPTIONS

    assert OPTIONS == STEPS and STEPS[0] == "scalar"  # the default: the scalar step


def test_math_atanh_stands_in_only_where_it_is_numpys():
    if lone.MATH_ATANH:
        grid = np.random.default_rng(1).uniform(-0.999, 0.999, 20000)
        assert np.arctanh(grid).tolist() == [math.atanh(x) for x in grid.tolist()]
    est = PPCEstimator(k=3e-3, k_r=5.0, rho0=0.1, rho_inf=0.005, lam=2.0)
    step = lone.LoneStep(KernelSpec((est, est), (20, 20), True, 0, False))
    assert step.atanh is (math.atanh if lone.MATH_ATANH else np.arctanh)


def test_the_numpy_arctanh_variant_is_the_kernel_bit_for_bit_too(monkeypatch):
    """Where numpy's arctanh is not the C library's (a vectorised loop), the loop calls numpy
    once per sub-step: that variant must be exact as well."""
    monkeypatch.setattr(lone, "MATH_ATANH", False)
    assert lone.LoneStep(random_cases(1, 1)[0][0]).atanh_kind == lone_code.ATANH_NUMPY
    assert mismatches(random_cases(28, 200) + captured("case1_event", "ppc", monkeypatch)) == 0
