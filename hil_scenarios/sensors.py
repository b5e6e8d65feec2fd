"""The ``[sensors]`` table of a scenario: what each node's BMS measures, and its own SoC.

Only with a physical plant (``[plant] model = "thevenin"``): the simulator then sends each node
a ``Sense`` frame (pack voltage and current, dbc/layout.py) after its ``Meas``, whose ``SoC``
is SNA and whose ``Load`` is the local load as measured; the node estimates its SoC itself
(bms_node/soc_estimator.py) and reports it in its ``Soc`` frame. Every measured value is
``true + offset + noise``, the noise Gaussian of the stated standard deviation from a
generator seeded by ``seed`` (one draw per node and signal per tick, in node order), then
quantised to the frame's grid (1 mV, 1 mA, 1e-5/h).

================== ========================================================================
key                meaning (default)
================== ========================================================================
enabled            false: the section is ignored, the nodes get the true SoC (true)
seed               the noise generator's seed (0)
voltage_noise_v    the pack voltage's noise, V, standard deviation (0.0045: 14 cells of a
                   cell monitor's 1.2 mV total error, root-sum-square)
voltage_offset_v   the pack voltage's offset, V (0)
current_noise_a    the current's noise, A, standard deviation (0.02)
current_offset_a   the current sensor's bias, A, positive reads as discharge (0.05)
load_noise         the local load's noise, 1/h, standard deviation (0)
load_offset        the local load's offset, 1/h (0)
rest_current_a     the node's estimator: below this |current| the pack is at rest (0.5)
rest_s             ... for this long before the estimate is set from the OCV (600)
bias_a             the current bias the node's estimator subtracts (its calibration, 0)
================== ========================================================================

Every bad key or value is one :class:`dbc.errors.ScenarioError` line naming the field
(``sensors.current_noise_a``), exit code 2 on the command line.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

KEYS = ("enabled", "seed", "voltage_noise_v", "voltage_offset_v", "current_noise_a",
        "current_offset_a", "load_noise", "load_offset", "rest_current_a", "rest_s",
        "bias_a")  # fmt: skip
#: The largest pack voltage the Sense frame carries, V, plain and classic SecOC layouts.
V_MAX_FRAME = {None: 262.142, "classic": 131.07, "fd": 262.142}
#: The largest |current| the Sense frame carries, A.
I_MAX_FRAME = 524.286
#: Bounds of the noise and offset keys (bess-hil's: far beyond any sensor).
MAX_V = 10.0
MAX_A = 100.0
MAX_LOAD = 1.0
MAX_REST_S = 86_400.0


@dataclass(frozen=True)
class SensorSpec:
    """``[sensors]`` parsed (see the module docstring)."""

    seed: int = 0
    voltage_noise_v: float = 0.0045
    voltage_offset_v: float = 0.0
    current_noise_a: float = 0.02
    current_offset_a: float = 0.05
    load_noise: float = 0.0
    load_offset: float = 0.0
    rest_current_a: float = 0.5
    rest_s: float = 600.0
    bias_a: float = 0.0


def _num(ctx: Any, tbl: Mapping[str, Any], key: str, low: float, high: float) -> float:
    default = getattr(SensorSpec, key)
    x = ctx.num(tbl, key, "sensors", default)
    if not (low <= x <= high) or math.isnan(x):
        ctx.fail(f"sensors.{key}", f"{key} = {x:g} is outside [{low:g}, {high:g}]")
    return float(x)


def parse_sensors(
    ctx: Any, data: Mapping[str, Any], plant: Any, security: Any
) -> SensorSpec | None:
    """The ``[sensors]`` table of ``data`` (absent or ``enabled = false``: None), checked
    against the plant (a physical one) and the Sense frame's ranges."""
    if "sensors" not in data:
        return None
    tbl = ctx.table(data["sensors"], "sensors")
    ctx.check_keys(tbl, "sensors", KEYS)
    enabled = tbl.get("enabled", True)
    if not isinstance(enabled, bool):
        ctx.fail("sensors.enabled", f"enabled must be true or false, got {enabled!r}")
    if not enabled:
        return None
    if not getattr(plant, "physical", False) or not all(
        hasattr(p, "ocv") and hasattr(p, "q_ah") for p in plant.params
    ):
        ctx.fail("sensors", 'sensors need a physical plant ([plant] model = "thevenin")')
    seed = ctx.int_(tbl, "seed", "sensors", 0)
    if not 0 <= seed < 2**63:
        ctx.fail("sensors.seed", f"seed = {seed} is outside 0 .. 2^63 - 1")
    spec = SensorSpec(
        seed=seed,
        voltage_noise_v=_num(ctx, tbl, "voltage_noise_v", 0.0, MAX_V),
        voltage_offset_v=_num(ctx, tbl, "voltage_offset_v", -MAX_V, MAX_V),
        current_noise_a=_num(ctx, tbl, "current_noise_a", 0.0, MAX_A),
        current_offset_a=_num(ctx, tbl, "current_offset_a", -MAX_A, MAX_A),
        load_noise=_num(ctx, tbl, "load_noise", 0.0, MAX_LOAD),
        load_offset=_num(ctx, tbl, "load_offset", -MAX_LOAD, MAX_LOAD),
        rest_current_a=_num(ctx, tbl, "rest_current_a", 0.0, MAX_A),
        rest_s=_num(ctx, tbl, "rest_s", 0.0, MAX_REST_S),
        bias_a=_num(ctx, tbl, "bias_a", -MAX_A, MAX_A),
    )
    profile = getattr(security, "profile", None) if getattr(security, "on", False) else None
    v_top = V_MAX_FRAME.get(profile, V_MAX_FRAME[None])
    for k, p in enumerate(getattr(plant, "params", ()) or ()):
        v_pack = p.n_series * p.v_max + abs(spec.voltage_offset_v) + 6 * spec.voltage_noise_v
        if v_pack > v_top:
            ctx.fail(
                "sensors",
                f"BESS {k + 1}'s pack reads up to {v_pack:g} V, above the Sense frame's "
                f"{v_top:g} V ({profile or 'plain'} layout)",
            )
        i_pack = p.n_parallel * p.i_max + abs(spec.current_offset_a) + 6 * spec.current_noise_a
        if i_pack > I_MAX_FRAME:
            ctx.fail(
                "sensors",
                f"BESS {k + 1}'s pack reads up to {i_pack:g} A, above the Sense frame's "
                f"{I_MAX_FRAME:g} A",
            )
    return spec


__all__ = ["KEYS", "SensorSpec", "parse_sensors"]
