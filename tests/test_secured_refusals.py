"""Node processes and bess-hil sim refuse a secured scenario in one line (they ran it without
security, silently, before): SecOC runs on the simulated bus in lockstep only for now."""

from __future__ import annotations

import pytest

from bus_sim.cli import main
from hil_scenarios import shipped


@pytest.mark.parametrize(
    "argv",
    [
        ["node", "--node-id", "1", str(shipped("case1_attack")), "-i", "virtual", "-c", "sr"],
        ["sim", str(shipped("case1_attack")), "-i", "virtual", "-c", "sr", "-q"],
    ],
)
def test_secured_scenario_is_refused_in_node_and_sim(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "[security]" in err[0] and "not in" in err[0], err
