"""A scenario's twin with periodic Est (for comparisons beside an event-triggered run)."""

from __future__ import annotations

import re

from hil_scenarios.loader import loads_scenario
from hil_scenarios.model import Scenario

_EST_EVENT = re.compile(r'(?m)^(\s*est\s*=\s*)"event"')


def periodic_twin(scenario: Scenario) -> Scenario:
    """``scenario`` with ``[communication] est = "periodic"``, its text changed to match (a
    run log embeds the text, and a log's reader rebuilds the scenario from it)."""
    if not scenario.communication.event:
        return scenario
    text = _EST_EVENT.sub(r'\1"periodic"', scenario.text, count=1)
    twin = loads_scenario(
        text, str(scenario.source), name=f"{scenario.name}_periodic", files=dict(scenario.files)
    )
    if twin.communication.event:  # pragma: no cover - an est line the pattern did not find
        raise ValueError(f'{scenario.source}: no est = "event" line to change')
    return twin
