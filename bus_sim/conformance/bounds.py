"""``bess-hil sim --dut N --bounds-only``: a DUT that runs another algorithm, judged on the
paper's bounds for its own estimates only.

The figures are those of the run's metrics (:mod:`bus_sim.analysis.metrics`), taken for the
DUT's column of the trace (:class:`bus_sim.conformance.series.NetworkSeries`, the same trace
the log gives) instead of the worst node:

``funnel``       max |xi| over the DUT's edges, both channels (|xhat_i - xhat_j| / rho(t_k)
                 from the two nodes' Est, raised to the MaxXi their Diag frames report): the
                 funnel held iff it stays < 1;
``power error``  max |Phat_i - P_a| over the settled window (:func:`settle_time`, the ticks
                 after a scripted node loss or reboot left out while the average re-settles),
                 P_a the mean of the live nodes' D_i, against Diam(G_live) * rho_inf / 2;
``SoC error``    the same for Ehat_i against E_a.

A run that ends before the settled window leaves the two errors n/a ("not reached"), as the
metrics do.
"""

from __future__ import annotations

import math

import numpy as np

from bms_node.graph import diameter, is_connected
from bus_sim.analysis.metrics import SETTLE_FRACTION, settle_time
from bus_sim.conformance.verdict import FAIL, NA, PASS, Check
from bus_sim.logs.trace import Trace


def _tick(trace: Trace, row: int, period_h: float) -> int:
    return int(round(float(trace.t[row]) / period_h))


def node_bounds(trace: Trace | None, scenario, node: int) -> list[Check]:
    """The bounds-only rows of ``node`` from ``trace`` (see the module docstring)."""
    names = ("funnel", "power error", "SoC error")
    if trace is None or node not in trace.node_ids:
        return [Check(name, NA, None, "no tick answered") for name in names]
    period_h = scenario.timing.period_h
    i = trace.node_ids.index(node)
    out = []
    cols = [e for e, (a, b) in enumerate(trace.edges) if node in (a, b)]
    if cols and np.isfinite(trace.rho_power).all():
        xi = np.maximum(trace.xi_power[:, cols].max(axis=1), trace.xi_soc[:, cols].max(axis=1))
        worst = int(np.argmax(xi))
        over = np.flatnonzero(xi >= 1.0)
        text = (
            f"max |xi| {xi[worst]:.3f} on the DUT's edges at tick {_tick(trace, worst, period_h)}"
        )
        if over.size:
            k = _tick(trace, int(over[0]), period_h)
            out.append(Check("funnel", FAIL, k, f"{text}; {over.size} tick(s) at or beyond 1"))
        else:
            out.append(Check("funnel", PASS, None, f"{text} (< 1)"))
    else:
        out.append(Check("funnel", NA, None, "no funnel (no edge, or no rho(t))"))
    gains = scenario.estimator
    t = trace.t
    settled = t >= settle_time(scenario)
    resettle = math.log(1.0 / SETTLE_FRACTION) / min(gains.power.k_r, gains.soc.k_r)
    for fault in scenario.faults:
        if fault.kind in ("node_loss", "reboot"):
            settled &= ~((t >= fault.t_start_h) & (t < fault.t_start_h + resettle))
    alive = trace.alive
    live_end = [nid for nid, a in zip(trace.node_ids, alive[-1]) if a]
    edges = [(a, b) for a, b in scenario.edges if a in live_end and b in live_end]
    diam = diameter(live_end, edges) if live_end and is_connected(live_end, edges) else math.nan
    n_live = np.maximum(alive.sum(axis=1), 1)
    judged = settled & alive[:, i]
    for name, est, true, rho_inf in (
        ("power error", trace.phat, trace.load, gains.power.rho_inf),
        ("SoC error", trace.ehat, trace.soc, gains.soc.rho_inf),
    ):
        bound = diam * rho_inf / 2.0
        if not judged.any() or math.isnan(bound):
            why = (
                f"not reached (settled from t = {settle_time(scenario):.3g} h)"
                if not judged.any()
                else "no bound (the live graph is split)"
            )
            out.append(Check(name, NA, None, why))
            continue
        avg = np.where(alive, true, 0.0).sum(axis=1) / n_live
        err = np.where(judged, np.abs(est[:, i] - avg), 0.0)
        worst = int(np.argmax(err))
        text = f"max {err[worst]:.3g} at tick {_tick(trace, worst, period_h)}, bound {bound:.3g}"
        over = np.flatnonzero(err > bound)
        if over.size:
            out.append(Check(name, FAIL, _tick(trace, int(over[0]), period_h), text))
        else:
            out.append(Check(name, PASS, None, text))
    return out
