"""The run summary's lines of a DC network (``[network]``): bus voltages against the stated
limits, energies and losses, both mismatches and the power flow's work, from
:meth:`bus_sim.plant.network.NetworkRun.summary` (the engine's result, ``result.network``)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


def _pct(part: float, whole: float) -> str:
    return f"{100.0 * part / whole:.3g} %" if whole else "n/a"


def network_lines(net: Mapping[str, Any]) -> list[str]:
    """The network's lines of the summary (see the module docstring)."""
    lo, hi = net["v_low"], net["v_high"]
    limits = f"{net['v_min']:g} .. {net['v_max']:g} V"
    if net["out_onsets"]:
        where = (
            f"LEFT the limits {limits}: {net['out_onsets']} onsets, {net['out_bus_substeps']} "
            "bus-sub-steps (bus_voltage events in the log)"
        )
    else:
        where = f"within the limits {limits}"
    ties = "" if net["groups"] == net["buses"] else f", {net['groups']} electrical nodes (ties)"
    lines = [
        f"network: {net['buses']} buses, {net['lines']} lines{ties}, V_nom {net['v_nom']:g} V; "
        f"bus voltage min {lo[0]:.2f} V (bus {lo[1]}, {lo[2]:.3f} h) / max {hi[0]:.2f} V "
        f"(bus {hi[1]}, {hi[2]:.3f} h): {where}"
    ]
    e_load = net["e_load_wh"]
    batt = (
        f", battery losses (R0, RC) {net['e_batt_wh']:.4g} Wh ({_pct(net['e_batt_wh'], e_load)}; "
        f"max {net['max_batt_w']:.3g} W)"
        if net["physical"]
        else ""
    )
    lines.append(
        f"  energy over {net['hours']:.4g} h: loads {e_load / 1000:.4g} kWh, converters "
        f"{net['e_out_wh'] / 1000:.4g} kWh (their references {net['e_ref_wh'] / 1000:.4g} kWh), "
        f"line losses {net['e_line_wh']:.4g} Wh ({_pct(net['e_line_wh'], e_load)}; max "
        f"{net['max_line_w']:.3g} W){batt}"
    )
    lines.append(
        "  mismatches: the paper's sum P* - sum D is the metrics table's (set-points against "
        f"loads; the verdict keeps it); the network's sum p_out - sum p_load (= the line "
        f"losses) max {net['max_mismatch_w']:.3g} W ({net['max_mismatch_pu']:.3g}/h); the "
        f"droop's share max |sum p_out - sum P*| {net['max_droop_w']:.3g} W; supply = demand + "
        f"line losses within {net['max_balance']:.1e} (relative, every sub-step)"
    )
    solves = max(net["substeps"], 1)
    bad = f", {net['unconverged']} NOT converged" if net["unconverged"] else ""
    lines.append(
        f"  power flow: {net['substeps']} sub-steps, Newton iterations mean "
        f"{net['iterations'] / solves:.2f} (max {net['max_iterations']}), "
        f"{net['factorisations']} factorisations, {net['resolves']} re-solves at battery "
        f"limits{bad}"
    )
    return lines
