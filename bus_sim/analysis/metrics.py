"""Run metrics, shared by every runner: reference, CAN-in-the-loop, and logs read back.

All computed from a :class:`bus_sim.logs.trace.Trace` and the scenario (gains, graph, faults):

funnel           max |xi| over the run per channel; the funnel held iff it stays < 1; the
                 number of recorded escapes (tick, edge) with |xi| >= 1.
steady-state     max_i |Phat_i - P_a| and max_i |Ehat_i - E_a| over the settled window, with
                 P_a = mean of the live nodes' D_i and E_a = mean of their E_i; the paper's
                 bound (Theorems 1 and 2) is Diam(G_live) * rho_inf / 2 for each channel.
a2 reach         the time each live BESS first reaches a2 (+ REACH_TOLERANCE), linearly
                 interpolated between ticks; the spread max - min in minutes.
mismatch         max |sum P_i - sum D_i| over the live nodes in the supply window (settled, and
                 before the first BESS reaches a2, minus SUPPLY_MARGIN_H); bound
                 n_live * Diam(G_live) * rho_inf / 2 (power channel).
chattering       total variation of P_i per hour over the supply window: mean and max over nodes.

Metrics that do not apply to a run are not computed and count neither way: the steady-state
errors and the mismatch when the run ends before the settled (supply) window, the a2 spread when
no BESS reaches a2 within the horizon (or some do, less than a minute before the run ends). The
table says "not reached" or "n/a" for them, :attr:`Metrics.checks` has ``None``, and only the
computed ones are in :attr:`Metrics.within_bounds` (the verdict and ``--check``).

Settled window: t >= t_settle, the time once the funnel has settled -- rho(t) is within
FUNNEL_SETTLED (10 %) of rho_inf in both channels, t = ln((rho0 - rho_inf) / (0.1 rho_inf)) /
lambda -- and the average's transient e^{-k_r t} is below SETTLE_FRACTION (1 %) of its start.
The paper's bound is asymptotic (t -> inf) and holds inside a funnel of width rho(t), so it can
only be asked of the errors once rho(t) is near rho_inf. After a node is lost, the next
ln(1/SETTLE_FRACTION) / k_r hours are excluded too (the average over the remaining nodes
re-converges at rate k_r).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from bms_node.graph import diameter, is_connected, reachable
from bus_sim.logs.trace import Trace
from hil_scenarios.model import Scenario

SETTLE_FRACTION = 0.01
#: The funnel has settled when rho(t) <= (1 + FUNNEL_SETTLED) * rho_inf.
FUNNEL_SETTLED = 0.1
#: A BESS "reaches a2" when E_i <= a2 + REACH_TOLERANCE (SoC fraction).
REACH_TOLERANCE = 1e-4
#: The supply window ends this long before the first BESS reaches a2 (h): in the last minutes
#: every allocation denominator (Ehat_i - a2) tends to 0 and the relative estimation error grows.
SUPPLY_MARGIN_H = 0.25
#: Names of the checks in the verdict line (the table rows above it give the figures).
SHORT_NAMES = {
    "power estimate error": "power error",
    "SoC estimate error": "SoC error",
    "a2 reached within 1 min": "a2 spread",
    "supply-demand mismatch": "mismatch",
}


@dataclass
class Metrics:
    kind: str
    max_xi_power: float
    max_xi_soc: float
    funnel_held: bool | None  # None: n/a (an event-triggered run without the nodes' state)
    violations: int
    t_settle_h: float
    err_power: float  # max |Phat_i - P_a| after settling, 1/h
    err_soc: float  # max |Ehat_i - E_a| after settling
    bound_power: float  # Diam(G) * rho_inf / 2 of the power channel
    bound_soc: float
    reach_times_h: list[float]  # per live node, nan if it never reached a2
    reach_spread_min: float
    mismatch: float  # max |sum P - sum D| in the supply window, 1/h
    bound_mismatch: float
    chatter_mean: float  # total variation of P_i per hour, mean over nodes
    chatter_max: float
    has_funnel: bool = True  # False for the comparators (no rho(t), no xi)
    t_end_h: float = math.inf  # time of the run's last tick, h
    #: the connected parts of the communication graph among the nodes live at the end (node
    #: ids; one part when connected, none when no node is live): with more than one, the
    #: consensus bounds do not apply to the whole and its figures read n/a (check per part)
    components: list = None  # type: ignore[assignment]

    @property
    def reached(self) -> int:
        """How many live BESSs reached a2 within the run."""
        return sum(1 for x in self.reach_times_h if math.isfinite(x))

    @property
    def spread_at_least_min(self) -> float:
        """Lower bound of the a2 spread (min): exact when all reached, else from the end."""
        if not self.reached:
            return math.nan
        if self.reached == len(self.reach_times_h):
            return self.reach_spread_min
        return (self.t_end_h - min(x for x in self.reach_times_h if math.isfinite(x))) * 60.0

    @property
    def checks(self) -> dict[str, bool | None]:
        """Each paper property: True when it holds, False when not, None when it does not
        apply to this run (not computed: see the module docstring)."""

        def bounded(value: float, bound: float) -> bool | None:
            return None if math.isnan(value) else bool(value <= bound)

        spread = self.spread_at_least_min
        if math.isnan(spread):
            a2 = None
        elif self.reached == len(self.reach_times_h):
            a2 = bool(spread <= 1.0)
        else:  # some still above a2 at the end: a failure once the bound is passed already
            a2 = False if spread > 1.0 else None
        out: dict[str, bool | None] = {
            "funnel held": self.funnel_held,
            "power estimate error": bounded(self.err_power, self.bound_power),
            "SoC estimate error": bounded(self.err_soc, self.bound_soc),
            "a2 reached within 1 min": a2,
            "supply-demand mismatch": bounded(self.mismatch, self.bound_mismatch),
        }
        parts = self.components
        if parts is not None and len(parts) != 1:  # only said when it fails
            out["a live node" if not parts else "live graph connected"] = False
        return out

    @property
    def within_bounds(self) -> dict[str, bool]:
        """Each paper property computed for this run, True when it holds."""
        return {name: ok for name, ok in self.checks.items() if ok is not None}

    @property
    def not_applicable(self) -> list[str]:
        """The paper properties this run does not reach (not computed)."""
        return [name for name, ok in self.checks.items() if ok is None]

    def as_dict(self) -> dict:
        return asdict(self)


def live_components(scenario: Scenario, live_ids: list[int]) -> list[list[int]]:
    """The connected parts of the communication graph among ``live_ids`` (in their order)."""
    live = set(live_ids)
    edges = [(a, b) for a, b in scenario.edges if a in live and b in live]
    left, parts = list(live_ids), []
    while left:
        part = reachable(live_ids, edges, left[0])
        parts.append([i for i in live_ids if i in part])
        left = [i for i in left if i not in part]
    return parts


def _live_graph_diameter(scenario: Scenario, live_ids: list[int]) -> float:
    """Diam(G_live) in hops; nan when the live graph is split or empty (no bound applies)."""
    live = set(live_ids)
    edges = [(a, b) for a, b in scenario.edges if a in live and b in live]
    if not live_ids or not is_connected(live_ids, edges):
        return math.nan
    return diameter(live_ids, edges)


def subtrace(trace: Trace, node_ids: list[int]) -> Trace:
    """``trace`` restricted to ``node_ids`` (columns) and the edges between them."""
    import dataclasses

    cols = [trace.node_ids.index(i) for i in node_ids]
    keep = set(node_ids)
    ecols = [e for e, (a, b) in enumerate(trace.edges) if a in keep and b in keep]
    edges = [trace.edges[e] for e in ecols]
    pick = {"soc", "power", "load", "phat", "ehat", "alive"}
    changes = {name: getattr(trace, name)[:, cols] for name in pick}
    if trace.est_sent is not None:
        changes["est_sent"] = trace.est_sent[:, cols]
    return dataclasses.replace(
        trace,
        node_ids=list(node_ids),
        edges=edges,
        xi_power=trace.xi_power[:, ecols],
        xi_soc=trace.xi_soc[:, ecols],
        violations=[v for v in trace.violations if set(v.edge) <= keep],
        **changes,
    )


def reach_times(t: np.ndarray, soc: np.ndarray, level: float) -> np.ndarray:
    """First time each column of ``soc`` falls to ``level``, interpolated; nan if never."""
    out = np.full(soc.shape[1], np.nan)
    for i in range(soc.shape[1]):
        below = np.flatnonzero(soc[:, i] <= level)
        if below.size == 0:
            continue
        k = below[0]
        if k == 0:
            out[i] = t[0]
            continue
        e0, e1 = soc[k - 1, i], soc[k, i]
        frac = (e0 - level) / (e0 - e1) if e0 != e1 else 1.0
        out[i] = t[k - 1] + frac * (t[k] - t[k - 1])
    return out


def settle_time(scenario: Scenario) -> float:
    """Hours after which the steady-state bounds are checked (see the module docstring)."""
    out = math.log(1.0 / SETTLE_FRACTION) / min(
        scenario.estimator.power.k_r, scenario.estimator.soc.k_r
    )
    for gains in (scenario.estimator.power, scenario.estimator.soc):
        excess = gains.rho0 - gains.rho_inf
        if excess > FUNNEL_SETTLED * gains.rho_inf:
            out = max(out, math.log(excess / (FUNNEL_SETTLED * gains.rho_inf)) / gains.lam)
    return out


def compute(trace: Trace, scenario: Scenario) -> Metrics:
    """All metrics of ``trace`` against the bounds of ``scenario``."""
    gains_p, gains_e = scenario.estimator.power, scenario.estimator.soc
    t = trace.t
    alive_end = trace.alive[-1]
    live_ids = [i for i, a in zip(trace.node_ids, alive_end) if a]
    components = live_components(scenario, live_ids)
    diam = _live_graph_diameter(scenario, live_ids)
    bound_p = diam * gains_p.rho_inf / 2.0
    bound_e = diam * gains_e.rho_inf / 2.0

    t_settle = settle_time(scenario)
    settled = t >= t_settle
    resettle = math.log(1.0 / SETTLE_FRACTION) / min(gains_p.k_r, gains_e.k_r)
    for fault in scenario.faults:
        if fault.kind in ("node_loss", "reboot"):
            settled &= ~((t >= fault.t_start_h) & (t < fault.t_start_h + resettle))

    alive = trace.alive
    n_live = np.maximum(alive.sum(axis=1), 1)
    p_avg = np.where(alive, trace.load, 0.0).sum(axis=1) / n_live
    e_avg = np.where(alive, trace.soc, 0.0).sum(axis=1) / n_live
    err_p_all = np.where(alive, np.abs(trace.phat - p_avg[:, None]), 0.0).max(axis=1)
    err_e_all = np.where(alive, np.abs(trace.ehat - e_avg[:, None]), 0.0).max(axis=1)
    err_p = float(err_p_all[settled].max()) if settled.any() else math.nan
    err_e = float(err_e_all[settled].max()) if settled.any() else math.nan
    if math.isnan(diam):  # split or no live node: the whole has no consensus bound
        err_p = err_e = math.nan

    live_cols = np.flatnonzero(alive_end)
    reach = reach_times(t, trace.soc[:, live_cols], scenario.a2 + REACH_TOLERANCE)
    spread = (
        float((np.nanmax(reach) - np.nanmin(reach)) * 60.0)
        if reach.size and np.isfinite(reach).all()
        else math.inf
    )
    first_reach = float(np.nanmin(reach)) if np.isfinite(reach).any() else float(t[-1])

    window = settled & (t <= first_reach - SUPPLY_MARGIN_H)
    supply = np.where(alive, trace.power, 0.0).sum(axis=1)
    demand = np.where(alive, trace.load, 0.0).sum(axis=1)
    mismatch = float(np.abs(supply - demand)[window].max()) if window.any() else math.nan
    if math.isnan(diam):
        mismatch = math.nan
    bound_mismatch = len(live_ids) * bound_p

    if window.sum() >= 2 and live_cols.size:
        p = trace.power[window][:, live_cols]
        span = float(t[window][-1] - t[window][0])
        tv = np.abs(np.diff(p, axis=0)).sum(axis=0) / span
        chatter_mean, chatter_max = float(tv.mean()), float(tv.max())
    else:
        chatter_mean = chatter_max = math.nan

    max_xi_p = float(trace.xi_power.max()) if trace.xi_power.size else 0.0
    max_xi_e = float(trace.xi_soc.max()) if trace.xi_soc.size else 0.0
    has_funnel = np.isfinite(trace.rho_power).all()
    held: bool | None = bool(max(max_xi_p, max_xi_e) < 1.0) if has_funnel else True
    if trace.state_missing:  # event-triggered, no node state: the estimates are unknown
        err_p = err_e = max_xi_p = max_xi_e = math.nan
        held = None
    return Metrics(
        kind=trace.kind,
        max_xi_power=max_xi_p,
        max_xi_soc=max_xi_e,
        funnel_held=held,
        violations=len(trace.violations),
        t_settle_h=t_settle,
        err_power=err_p,
        err_soc=err_e,
        bound_power=bound_p,
        bound_soc=bound_e,
        reach_times_h=[float(x) for x in reach],
        reach_spread_min=spread,
        mismatch=mismatch,
        bound_mismatch=bound_mismatch,
        chatter_mean=chatter_mean,
        chatter_max=chatter_max,
        has_funnel=bool(has_funnel),
        t_end_h=float(t[-1]),
        components=components,
    )


def format_table(metrics: list[Metrics], verdicts: list[str] | None = None) -> str:
    """The metrics of one or more runs as an aligned text table, one column per run;
    ``verdicts``: the verdict line's cells (default: from each run's paper checks)."""

    def fmt(x: float, spec: str = ".3g") -> str:
        return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)

    rows: list[tuple[str, list[str]]] = [
        ("estimator", [m.kind for m in metrics]),
        (
            "max |xi| power / soc",
            [
                f"{m.max_xi_power:.3f} / {m.max_xi_soc:.3f}" if m.has_funnel else "no funnel"
                for m in metrics
            ],
        ),
        (
            "funnel held (violations)",
            [
                "n/a"
                if m.funnel_held is None
                else f"{'yes' if m.funnel_held else 'NO'} ({m.violations})"
                if m.has_funnel
                else "-"
                for m in metrics
            ],
        ),
        (
            "steady state from (h)",
            [
                f"{m.t_settle_h:.2f}" + (" (not reached)" if m.t_settle_h > m.t_end_h else "")
                for m in metrics
            ],
        ),
        (
            "|Phat - Pa| (bound)",
            [f"{fmt(m.err_power, '.2e')} ({fmt(m.bound_power, '.2e')})" for m in metrics],
        ),
        (
            "|Ehat - Ea| (bound)",
            [f"{fmt(m.err_soc, '.2e')} ({fmt(m.bound_soc, '.2e')})" for m in metrics],
        ),
        ("a2 reached at (h)", [_reach_cell(m) for m in metrics]),
        ("a2 spread (min)", [_spread_cell(m) for m in metrics]),
        (
            "|sum P - sum D| (bound)",
            [f"{fmt(m.mismatch, '.2e')} ({fmt(m.bound_mismatch, '.2e')})" for m in metrics],
        ),
        (
            "chattering TV(P)/h mean/max",
            [f"{fmt(m.chatter_mean)} / {fmt(m.chatter_max)}" for m in metrics],
        ),
    ]
    width0 = max(len(r[0]) for r in rows)
    widths = [max(len(r[1][c]) for r in rows) for c in range(len(metrics))]
    lines = []
    for label, cells in rows:
        lines.append(
            "  ".join([label.ljust(width0)] + [cell.ljust(w) for cell, w in zip(cells, widths)])
        )
    lines.insert(1, "-" * len(lines[0]))
    if verdicts is None:
        verdicts = [paper_verdict(m) for m in metrics]
    lines.append("  ".join(["verdict".ljust(width0)] + list(verdicts)))
    return "\n".join(lines)


def paper_verdict(m: Metrics) -> str:
    """The verdict of the paper's checks alone: ``all within paper bounds`` or ``outside: ...``
    with the checks that do not apply in parentheses (a run's full verdict, which also judges
    its coverage and completion, is :meth:`bus_sim.analysis.outcome.Outcome.verdict`)."""
    failed = [name for name, ok in m.within_bounds.items() if not ok]
    verdict = "all within paper bounds" if not failed else "outside: " + ", ".join(failed)
    if m.not_applicable:
        short = ", ".join(SHORT_NAMES.get(name, name) for name in m.not_applicable)
        verdict += f" (n/a for this run: {short})"
    return verdict


def _reach_cell(m: Metrics) -> str:
    if not m.reached:
        return f"not reached (run ends at {m.t_end_h:.3g} h)"
    return " ".join(f"{x:.3f}" if math.isfinite(x) else "not-reached" for x in m.reach_times_h)


def _spread_cell(m: Metrics) -> str:
    if not m.reached:
        return "n/a (a2 not reached)"
    if m.reached < len(m.reach_times_h):
        missing = len(m.reach_times_h) - m.reached
        return f">= {m.spread_at_least_min:.3f} ({missing} not reached)"
    return f"{m.reach_spread_min:.3f}"
