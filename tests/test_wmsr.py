"""The W-MSR-style resilient rule: graph robustness check at load, the trim mask, and one
compromised node's pull on the honest estimates with and without the rule."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from bms_node import graph as g
from bms_node.wmsr import keep_mask
from bus_sim.logs.log_trace import load_run
from bus_sim.runners.simbus_lockstep import run_simbus
from dbc.errors import ScenarioError
from hil_scenarios.loader import load_scenario, loads_scenario

ROOT = Path(__file__).resolve().parents[1]
WMSR = ROOT / "hil_scenarios" / "case1_wmsr.toml"


@pytest.mark.parametrize(
    ("graph", "r", "robust"),
    [
        (g.ring([1, 2, 3, 4]), 1, True),
        (g.ring([1, 2, 3, 4]), 2, False),
        (g.ring(list(range(1, 9))), 2, False),
        (g.complete([1, 2, 3, 4]), 2, True),
        (g.complete([1, 2, 3, 4]), 3, False),
        (g.complete([1, 2, 3, 4, 5]), 3, True),
        (g.line([1, 2, 3]), 1, True),
    ],
)
def test_exact_robustness(graph, r, robust):
    ids = sorted({v for e in graph for v in e})
    assert g.is_r_robust(ids, graph, r) is robust


def test_sufficient_condition_above_the_exact_limit():
    ids = list(range(1, 13))
    ok, how = g.robust_enough(ids, g.complete(ids), 3)
    assert ok and "min degree >= 8" in how
    ok, _ = g.robust_enough(ids, g.ring(ids), 3)
    assert not ok


def test_loader_refuses_f1_on_the_papers_ring():
    text = (ROOT / "hil_scenarios" / "case1.toml").read_text() + "\n[security]\nresilient_f = 1\n"
    with pytest.raises(ScenarioError, match=r"security.resilient_f: .*needs a 3-robust graph"):
        loads_scenario(text)
    assert load_scenario(WMSR).security.resilient_f == 1


def test_keep_mask_trims_the_extremes_per_side():
    own = np.array([[0.5, 0.0]])
    # node 0's edges: values 0.9, 0.6, 0.1, 0.4; node 1's: 1.0
    nbr = np.array([[0.9, 0.6, 0.1, 0.4, 1.0]])
    owner = np.array([0, 0, 0, 0, 1])
    assert keep_mask(own, nbr, owner, 1).tolist() == [[0.0, 1.0, 0.0, 1.0, 0.0]]
    assert keep_mask(own, nbr, owner, 0).tolist() == [[1.0] * 5]


def _run(f: int, attack: bool, tmp_path) -> np.ndarray:
    text = WMSR.read_text()
    text = re.sub(r"(?m)^duration_h = .*$", "duration_h = 1.0", text)
    text = text.replace("resilient_f = 1", f"resilient_f = {f}")
    if attack:
        text += '\n[[faults]]\nkind = "compromised"\nnode = 2\nt_h = 0.0\npower_offset = 0.05\n'
    log = str(tmp_path / f"{f}{attack}.mcap")
    run_simbus(loads_scenario(text, source=str(WMSR), base_dir=WMSR.parent), log)
    return load_run(log).trace.phat[:, [0, 2, 3, 4]]  # the honest nodes


def test_rule_bounds_a_compromised_nodes_pull(tmp_path):
    pull = {f: np.abs(_run(f, True, tmp_path) - _run(f, False, tmp_path)).max() for f in (0, 1)}
    assert pull[1] < pull[0] / 5
