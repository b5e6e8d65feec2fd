"""Variants of a loaded scenario: its twin with periodic Est (for comparisons beside an
event-triggered run) and the scenario cut to a shorter horizon (``--duration-h``)."""

from __future__ import annotations

import dataclasses
import math
import re

from dbc.errors import BessHilError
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


def cut_duration(scenario: Scenario, hours: float | None, option: str = "--duration-h") -> Scenario:
    """``scenario`` run for ``hours`` (h) instead of its ``timing.duration_h``: at least one
    period, at most the file's duration (a one-line :class:`BessHilError` naming ``option``
    otherwise). ``None`` leaves it as it is."""
    if hours is None:
        return scenario
    full = scenario.timing.duration_h
    if not math.isfinite(hours) or hours <= 0:
        raise BessHilError(f"{option} {hours:g}: the horizon must be a positive number of hours")
    if hours > full + 1e-12:
        raise BessHilError(
            f"{option} {hours:g}: at most the scenario's timing.duration_h = {full:g} h"
        )
    if hours < scenario.timing.period_h:
        raise BessHilError(
            f"{option} {hours:g}: shorter than one period ({scenario.timing.period_s:g} s)"
        )
    timing = dataclasses.replace(scenario.timing, duration_h=float(hours))
    return dataclasses.replace(scenario, timing=timing, cut_h=float(hours))
