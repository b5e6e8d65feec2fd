"""The campaign's TOML writer (bus_sim/campaign/tomlw.py) round-trips through tomllib,
characters beyond the Basic Multilingual Plane and control characters included."""

from __future__ import annotations

import pytest
import tomllib

from bus_sim.campaign.tomlw import dumps


@pytest.mark.parametrize(
    "value", ["plain", "emoji \U0001f600 and \U00010348", "é ü ß", "\x7f", '\x00\t\n"\\', ""]
)
def test_strings_round_trip(value):
    doc = {"name": value, "nested": {"k y": [value, 1, 2.5, True]}}
    assert tomllib.loads(dumps(doc)) == doc
