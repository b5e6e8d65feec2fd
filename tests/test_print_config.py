"""``bess-hil node --print-config``: node N's parameters as JSON, for any scenario (also those a
node process cannot run), and one line for a node the scenario does not have."""

from __future__ import annotations

import json

import pytest

from bus_sim.cli import main
from dbc.secoc.keys import simulation_keys
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario
from hil_scenarios.node_params import node_params


@pytest.mark.parametrize("name", ["case1", "case1_attack", "case1_event"])
def test_print_config_prints_the_node_params(name, capsys):
    path = str(shipped(name))
    assert main(["node", path, "--node-id", "3", "--print-config"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads(json.dumps(node_params(load_scenario(path), 3)))
    assert printed["node_id"] == 3 and printed["neighbours"]
    text = json.dumps(printed)
    security = printed["security"]
    if security["profile"] != "off":  # key ids only, never a key (in hex or any other spelling)
        ring = simulation_keys(security["simulation_seed"], security["keys"])
        for name in security["keys"]:
            key = ring._keys[name]
            assert key.hex() not in text.lower() and str(list(key)) not in text


def test_print_config_of_a_node_the_scenario_lacks_is_one_line(capsys):
    assert main(["node", str(shipped("case1")), "--node-id", "9", "--print-config"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--node-id 9" in err
