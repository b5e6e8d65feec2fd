"""Run reports: the paper's Section 5 figures (PNG, SVG, PDF) and a Markdown/HTML summary.

Figures of the first (main) trace, as the paper draws each case (the names of the PNGs; each
other format of :data:`FORMATS` has its own suffix, ``soc.svg``, ``soc.pdf``):

``soc.png``            E_i (solid) and Ehat_i (dashed) per BESS, the live average E_a, the line a2.
``power.png``          P_i (solid) and Phat_i (dashed) per BESS, the live average load P_a.
``consensus.png``      per undirected edge, Phat_i - Phat_j and Ehat_i - Ehat_j inside the funnel
                       +-rho(t) (symmetric-log axis, linear inside +-rho_inf, the rho_inf band
                       shaded), and the modulated error |xi| with the funnel edge |xi| = 1.
``supply_demand.png``  sum P_i against sum D_i over the live nodes, and the mismatch with its
                       bound n_live * Diam(G) * rho_inf / 2.
``comparison.png``     only with more than one trace (Case 2): every trace side by side on the
                       same axes (power, SoC, mismatch), with magnified windows
                       (:data:`ZOOM_WINDOW_H`) of BESS 1's power and SoC estimate that show the
                       chattering.

Conventions: time in h, SoC as a fraction (unit "1"), proportional power in 1/h; symbols in
matplotlib's mathtext (Phat_i, |xi_ij| and rho_inf typeset as in the paper), titles name the case and the
run in words ("prescribed-performance estimator, on the CAN bus"). A node that dies
(``Trace.alive`` False) has its lines ended there, marked with an "x" and a dotted vertical line;
funnel escapes (``Trace.violations``) shade their ticks red on the consensus panels, are red
markers on the |xi| panels (up to :data:`MAX_ESCAPE_MARKERS` of them) and are counted in the
titles. A power axis is clipped at 1.15 x the 99.5th percentile of |P_i| (or the largest load) so
the end-of-discharge peaks of a comparator do not flatten the rest; the panel then says how high
the peaks go.

Rendering uses :class:`matplotlib.figure.Figure` with the Agg canvas directly, never pyplot's
global figure manager, so a report leaks no figures and works without a display. Importing this
module selects the Agg backend unless pyplot is already in use (then it leaves the user's backend
alone: the figures are drawn on Agg canvases either way).
"""

from __future__ import annotations

import dataclasses
import html
import math
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import matplotlib

if "matplotlib.pyplot" not in sys.modules:
    matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from bus_sim.analysis.metrics import Metrics, compute, format_table, paper_verdict  # noqa: E402
from bus_sim.logs.trace import (
    Trace,  # noqa: E402
    clip_trace,  # noqa: E402,F401 - re-exported
)
from hil_scenarios.model import Scenario  # noqa: E402

DPI = 110
#: Magnified window of the comparison figure (h); moved into the run when it ends earlier.
ZOOM_WINDOW_H = (3.0, 3.25)
#: Above this many funnel escapes on a channel they are shown as shaded spans only.
MAX_ESCAPE_MARKERS = 300
#: File names of the figures, in the order the summary shows them.
FIGURES = {
    "soc": "soc.png",
    "power": "power.png",
    "consensus": "consensus.png",
    "supply_demand": "supply_demand.png",
    "comparison": "comparison.png",
}


# ---------------------------------------------------------------------------------------------
# helpers


def _colours(n: int) -> list:
    cmap = matplotlib.colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def _masked(values: np.ndarray, alive: np.ndarray) -> np.ndarray:
    """``values`` with NaN where the node is not alive: the line ends where the node dies."""
    return np.where(alive, values, np.nan)


def _deaths(trace: Trace) -> list[tuple[int, float, int]]:
    """(column, time of the last live sample, tick index) of every alive -> dead transition."""
    out = []
    alive = trace.alive
    for k, i in zip(*np.nonzero(alive[:-1] & ~alive[1:])):
        out.append((int(i), float(trace.t[k]), int(k)))
    return out


def _live_mean(values: np.ndarray, alive: np.ndarray) -> np.ndarray:
    n_live = alive.sum(axis=1)
    total = np.where(alive, values, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n_live > 0, total / np.maximum(n_live, 1), np.nan)


def _mark_deaths(ax, trace: Trace, values: np.ndarray, colours: list, label: bool = True) -> None:
    for i, t_dead, k in _deaths(trace):
        ax.plot([t_dead], [values[k, i]], marker="x", color=colours[i], ms=8, mew=2, zorder=5)
        ax.axvline(t_dead, color="0.4", ls=":", lw=1)
        if label:
            ax.annotate(
                f"BESS {trace.node_ids[i]} lost",
                xy=(t_dead, 1.0),
                xycoords=("data", "axes fraction"),
                xytext=(3, -3),
                textcoords="offset points",
                va="top",
                fontsize="small",
                color="0.3",
            )


def _node_handles(trace: Trace, colours: list) -> list[Line2D]:
    return [
        Line2D([], [], color=colours[i], lw=2, label=f"BESS {node}")
        for i, node in enumerate(trace.node_ids)
    ]


def _style_handles(*items: tuple[str, dict]) -> list[Line2D]:
    return [Line2D([], [], label=label, **style) for label, style in items]


def _legend_right(ax, handles: list) -> None:
    ax.legend(
        handles=handles,
        loc="upper left",
        bbox_to_anchor=(1.01, 1.0),
        fontsize="small",
        frameon=False,
        ncol=2 if len(handles) > 16 else 1,
    )


def _power_limits(traces: Iterable[Trace]) -> tuple[float, float, float]:
    """(bottom, top, largest |P|) of a power axis shared by ``traces``."""
    lo, hi, peak = 0.0, 0.0, 0.0
    for tr in traces:
        p = tr.power[tr.alive]
        d = np.abs(tr.load)
        est = np.abs(tr.phat[tr.alive])
        if p.size:
            peak = max(peak, float(np.nanmax(np.abs(p))))
            hi = max(hi, float(np.nanpercentile(p, 99.5)), float(np.nanpercentile(est, 99.5)))
            lo = min(lo, float(np.nanpercentile(p, 0.5)))
        if d.size:
            hi = max(hi, float(np.nanmax(tr.load)))
            lo = min(lo, float(np.nanmin(tr.load)))
    hi = hi * 1.15 if hi > 0 else 1.0
    lo = lo * 1.15
    return lo, hi, peak


def _note_clip(ax, trace: Trace, top: float) -> None:
    p = np.where(trace.alive, trace.power, np.nan)
    if not np.isfinite(p).any():
        return
    k, i = np.unravel_index(np.nanargmax(p), p.shape)
    if p[k, i] > top:
        ax.text(
            0.99,
            0.97,
            f"off scale: P_{trace.node_ids[i]} peaks at {p[k, i]:.3g} 1/h at {trace.t[k]:.2f} h",
            transform=ax.transAxes,
            ha="right",
            va="top",
            fontsize="small",
            color="0.25",
        )


def _zoom_window(t: np.ndarray) -> tuple[float, float]:
    a, b = ZOOM_WINDOW_H
    t0, t1 = float(t[0]), float(t[-1])
    if b <= t1:
        return a, b
    width = min(b - a, (t1 - t0) / 4)
    mid = t0 + (t1 - t0) / 2
    return mid - width / 2, mid + width / 2


def _decade_below(x: float) -> float:
    """The power of ten at or below ``x`` (1e-6 at least): a symlog threshold on a tick."""
    return 10.0 ** math.floor(math.log10(max(x, 1e-6)))


def _has_funnel(rho: np.ndarray) -> bool:
    return rho.size > 0 and bool(np.isfinite(rho).all())


#: Estimator kinds as the titles name them.
ESTIMATOR_NAMES = {
    "ppc": "prescribed-performance",
    "linear": "linear",
    "prescribed_time": "prescribed-time",
}
#: Trace modes as the titles name them.
MODE_NAMES = {
    "bus": "on the CAN bus",
    "fixed": "reference, sample-and-hold",
    "continuous": "reference, continuous time",
}


def case_title(scenario: Scenario) -> str:
    """The case as a reader names it: the description's head ("Case 1 (effectiveness)")."""
    head = scenario.description.split(":", 1)[0].strip() if scenario.description else ""
    return head if head and len(head) <= 40 else scenario.name


def describe_run(trace: Trace) -> str:
    """A trace in words: "prescribed-performance estimator, on the CAN bus"."""
    kind = ESTIMATOR_NAMES.get(trace.kind, trace.kind)
    return f"{kind} estimator, {MODE_NAMES.get(trace.mode, trace.mode)}"


def _title(scenario: Scenario, label: str, trace: Trace, what: str) -> str:
    return f"{case_title(scenario)}: {what}\n{describe_run(trace)}"


def _save(fig: Figure, path: Path) -> Path:
    """``fig`` to ``path``, the format by its suffix (png, svg, pdf)."""
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI, metadata=_METADATA.get(path.suffix.lower()))
    return path


#: File metadata without a creation date, so a report is the same bytes each time.
_METADATA = {".svg": {"Date": None}, ".pdf": {"CreationDate": None}, ".png": {}}
#: Figure formats a report writes (``--format``).
FORMATS = ("png", "svg", "pdf")


def _new_figure(width: float, height: float) -> Figure:
    return Figure(figsize=(width, height), layout="constrained")


# ---------------------------------------------------------------------------------------------
# figures


def figure_soc(scenario: Scenario, label: str, trace: Trace) -> Figure:
    """Figure 1: E_i and Ehat_i per BESS, E_a, a2."""
    fig = _new_figure(9.0, 4.8)
    ax = fig.add_subplot()
    colours = _colours(trace.n)
    soc = _masked(trace.soc, trace.alive)
    ehat = _masked(trace.ehat, trace.alive)
    for i in range(trace.n):
        ax.plot(trace.t, soc[:, i], color=colours[i], lw=1.8)
        ax.plot(trace.t, ehat[:, i], color=colours[i], lw=1.2, ls="--")
    ax.plot(trace.t, _live_mean(trace.soc, trace.alive), color="k", lw=1.0, ls=":")
    ax.axhline(scenario.a2, color="firebrick", lw=1.0, ls="-.")
    _mark_deaths(ax, trace, soc, colours)
    ax.set_xlim(trace.t[0], trace.t[-1])
    ax.set_xlabel(r"time $t$ (h)")
    ax.set_ylabel(r"SoC $E_i$, estimate $\hat E_i$ (1)")
    ax.set_title(_title(scenario, label, trace, r"SoC $E_i$ and SoC balance estimates $\hat E_i$"))
    ax.grid(alpha=0.3)
    _legend_right(
        ax,
        _node_handles(trace, colours)
        + _style_handles(
            (r"$E_i$ (solid)", {"color": "0.3", "lw": 1.8}),
            (r"$\hat E_i$ (dashed)", {"color": "0.3", "lw": 1.2, "ls": "--"}),
            (r"$E_a$ (live mean)", {"color": "k", "lw": 1.0, "ls": ":"}),
            (f"$a_2$ = {scenario.a2:g}", {"color": "firebrick", "lw": 1.0, "ls": "-."}),
        ),
    )
    return fig


def figure_power(scenario: Scenario, label: str, trace: Trace) -> Figure:
    """Figure 2: P_i and Phat_i per BESS, the average load P_a."""
    fig = _new_figure(9.0, 4.8)
    ax = fig.add_subplot()
    colours = _colours(trace.n)
    power = _masked(trace.power, trace.alive)
    phat = _masked(trace.phat, trace.alive)
    for i in range(trace.n):
        ax.plot(trace.t, power[:, i], color=colours[i], lw=1.5)
        ax.plot(trace.t, phat[:, i], color=colours[i], lw=1.2, ls="--")
    ax.plot(trace.t, _live_mean(trace.load, trace.alive), color="k", lw=1.0, ls=":")
    _mark_deaths(ax, trace, power, colours)
    lo, hi, _ = _power_limits([trace])
    ax.set_ylim(lo, hi)
    _note_clip(ax, trace, hi)
    ax.set_xlim(trace.t[0], trace.t[-1])
    ax.set_xlabel(r"time $t$ (h)")
    ax.set_ylabel(r"power $P_i$, estimate $\hat P_i$ (1/h)")
    ax.set_title(
        _title(scenario, label, trace, r"power $P_i$ and power sharing estimates $\hat P_i$")
    )
    ax.grid(alpha=0.3)
    _legend_right(
        ax,
        _node_handles(trace, colours)
        + _style_handles(
            (r"$P_i$ (solid)", {"color": "0.3", "lw": 1.5}),
            (r"$\hat P_i$ (dashed)", {"color": "0.3", "lw": 1.2, "ls": "--"}),
            (r"$P_a$ (live mean load)", {"color": "k", "lw": 1.0, "ls": ":"}),
        ),
    )
    return fig


def _edge_differences(trace: Trace, values: np.ndarray) -> np.ndarray:
    pos = {node: p for p, node in enumerate(trace.node_ids)}
    out = np.full((trace.t.size, len(trace.edges)), np.nan)
    for e, (a, b) in enumerate(trace.edges):
        ia, ib = pos[a], pos[b]
        up = trace.alive[:, ia] & trace.alive[:, ib]
        out[:, e] = np.where(up, values[:, ia] - values[:, ib], np.nan)
    return out


def _edge_up(trace: Trace) -> np.ndarray:
    pos = {node: p for p, node in enumerate(trace.node_ids)}
    up = np.zeros((trace.t.size, len(trace.edges)), dtype=bool)
    for e, (a, b) in enumerate(trace.edges):
        up[:, e] = trace.alive[:, pos[a]] & trace.alive[:, pos[b]]
    return up


def figure_consensus(scenario: Scenario, label: str, trace: Trace) -> Figure:
    """Figure 3: consensus errors per edge in the funnel +-rho(t), and |xi| with its limit 1."""
    channels = (
        ("power", r"$\hat P_i - \hat P_j$ (1/h)", trace.phat, trace.rho_power, trace.xi_power,
         scenario.estimator.power.rho_inf),
        ("soc", r"$\hat E_i - \hat E_j$ (1)", trace.ehat, trace.rho_soc, trace.xi_soc,
         scenario.estimator.soc.rho_inf),
    )  # fmt: skip
    funnel = any(_has_funnel(ch[3]) for ch in channels)
    rows = 2 if funnel else 1
    fig = _new_figure(12.0, 3.6 * rows + 0.6)
    axes = np.atleast_2d(fig.subplots(rows, 2, sharex=True, squeeze=False))
    m = len(trace.edges)
    cmap = matplotlib.colormaps["tab10" if m <= 10 else "tab20"]
    colours = [cmap(e % cmap.N) for e in range(m)]
    up = _edge_up(trace)
    by_channel: dict[str, list] = {"power": [], "soc": []}
    for v in trace.violations:
        by_channel.setdefault(v.channel, []).append(v)
    for c, (name, ylabel, values, rho, xi, rho_inf) in enumerate(channels):
        ax = axes[0, c]
        diff = _edge_differences(trace, values)
        for e in range(m):
            ax.plot(trace.t, diff[:, e], color=colours[e], lw=1.0)
        if _has_funnel(rho):
            ax.plot(trace.t, rho, color="k", lw=1.3)
            ax.plot(trace.t, -rho, color="k", lw=1.3)
        ax.axhspan(-rho_inf, rho_inf, color="tab:green", alpha=0.12, lw=0)
        ax.set_yscale("symlog", linthresh=rho_inf, linscale=1.5)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        what = "power sharing" if name == "power" else "SoC balance"
        ax.set_title(f"{what} estimator: consensus error per edge")
        if rows == 2:
            ax2 = axes[1, c]
            xi_plot = np.where(up, xi, np.nan) if _has_funnel(rho) else np.full_like(xi, np.nan)
            for e in range(m):
                ax2.plot(trace.t, xi_plot[:, e], color=colours[e], lw=1.0)
            ax2.axhline(1.0, color="firebrick", ls="--", lw=1.2)
            peak = float(np.nanmax(xi_plot)) if np.isfinite(xi_plot).any() else 0.0
            top = min(max(1.1, 1.05 * peak), 3.0)
            hits = by_channel.get(name, [])
            if hits:
                for a, b in _escape_spans(trace.t, [v.t for v in hits]):
                    for axx in (ax, ax2):
                        axx.axvspan(a, b, color="red", alpha=0.12, lw=0)
                if len(hits) <= MAX_ESCAPE_MARKERS:
                    ax2.scatter(
                        [v.t for v in hits],
                        [min(v.value, top * 0.98) for v in hits],
                        marker="x",
                        color="red",
                        s=30,
                        zorder=5,
                    )
            if peak > top:
                ax2.text(
                    0.99,
                    0.97,
                    f"off scale: max $|\\xi_{{ij}}|$ = {peak:.3g}",
                    transform=ax2.transAxes,
                    ha="right",
                    va="top",
                    fontsize="small",
                    color="firebrick",
                )
            ax2.set_ylim(0.0, top)
            ax2.set_ylabel(r"$|\xi_{ij}|$ (1)")
            ax2.set_title(
                f"$|\\xi_{{ij}}| = |e_{{ij}}| / \\rho(t)$: max {peak:.3f}, "
                f"{len(hits)} funnel escape{'s' if len(hits) != 1 else ''}"
            )
            ax2.grid(alpha=0.3)
        if trace.alive.size:
            _mark_death_lines(axes[:, c], trace)
    for ax in axes[-1]:
        ax.set_xlabel(r"time $t$ (h)")
        ax.set_xlim(trace.t[0], trace.t[-1])
    handles = [Line2D([], [], color=colours[e], lw=1.5, label=f"edge {a}-{b}")
               for e, (a, b) in enumerate(trace.edges)]  # fmt: skip
    handles += _style_handles(
        (r"funnel $\pm\rho(t)$", {"color": "k", "lw": 1.3}),
        (r"$\pm\rho_\infty$ band", {"color": "tab:green", "alpha": 0.3, "lw": 6}),
    )
    if rows == 2:
        handles += _style_handles(
            (r"$|\xi_{ij}| = 1$", {"color": "firebrick", "ls": "--", "lw": 1.2})
        )
        if trace.violations:
            handles.append(
                Line2D([], [], color="red", marker="x", ls="", label=r"escape $|\xi_{ij}| \geq 1$")
            )
            handles += _style_handles(
                ("ticks with an escape", {"color": "red", "alpha": 0.25, "lw": 6})
            )
    _legend_right(axes[0, 1], handles)
    suffix = "" if funnel else " (no funnel)"
    fig.suptitle(_title(scenario, label, trace, "consensus errors and funnel" + suffix))
    return fig


def _escape_spans(t: np.ndarray, times: Sequence[float]) -> list[tuple[float, float]]:
    """Merge the ticks with a funnel escape into (start, end) spans of consecutive ticks."""
    ks = np.unique(np.clip(np.searchsorted(t, np.asarray(times), side="left"), 0, t.size - 1))
    spans: list[tuple[float, float]] = []
    start = prev = int(ks[0])
    for k in ks[1:]:
        if k > prev + 1:
            spans.append((float(t[max(start - 1, 0)]), float(t[prev])))
            start = int(k)
        prev = int(k)
    spans.append((float(t[max(start - 1, 0)]), float(t[prev])))
    return spans


def _mark_death_lines(axes: Iterable, trace: Trace) -> None:
    for _, t_dead, _ in _deaths(trace):
        for ax in axes:
            ax.axvline(t_dead, color="0.4", ls=":", lw=1)


def _supply_demand(trace: Trace) -> tuple[np.ndarray, np.ndarray]:
    supply = np.where(trace.alive, trace.power, 0.0).sum(axis=1)
    demand = np.where(trace.alive, trace.load, 0.0).sum(axis=1)
    return supply, demand


def figure_supply_demand(scenario: Scenario, label: str, trace: Trace, metrics: Metrics) -> Figure:
    """Figure 4: sum P_i against sum D_i over the live nodes, and their difference."""
    fig = _new_figure(9.0, 6.0)
    ax, ax2 = fig.subplots(2, 1, sharex=True, height_ratios=(3, 2))
    supply, demand = _supply_demand(trace)
    ax.plot(trace.t, supply, color="tab:blue", lw=1.8, label=r"supply $\sum P_i$ (live)")
    ax.plot(trace.t, demand, color="k", lw=1.2, ls="--", label=r"demand $\sum D_i$ (live)")
    ax.set_ylabel("power (1/h)")
    ax.set_title(_title(scenario, label, trace, "power supply and demand"))
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize="small")
    mismatch = supply - demand
    bound = metrics.bound_mismatch
    ax2.plot(trace.t, mismatch, color="tab:purple", lw=1.2, label=r"$\sum P_i - \sum D_i$")
    if math.isfinite(bound) and bound > 0:
        ax2.axhspan(
            -bound, bound, color="tab:green", alpha=0.12, lw=0, label=f"$\\pm$bound {bound:.3g}"
        )
    else:  # a split graph or no live node: no bound applies to the whole
        bound = float(np.nanmax(np.abs(mismatch))) if np.isfinite(mismatch).any() else 1e-3
    ax2.set_yscale("symlog", linthresh=_decade_below(max(bound, 1e-6) / 4), linscale=2.0)
    ax2.set_ylabel(r"mismatch $\sum P_i - \sum D_i$ (1/h)")
    ax2.set_xlabel(r"time $t$ (h)")
    ax2.set_xlim(trace.t[0], trace.t[-1])
    ax2.grid(alpha=0.3)
    ax2.legend(loc="lower left", fontsize="small")
    _mark_death_lines([ax, ax2], trace)
    return fig


def figure_comparison(
    scenario: Scenario, traces: Mapping[str, Trace], metrics: Mapping[str, Metrics] | None = None
) -> Figure:
    """Case 2: every trace side by side on the same axes, with magnified windows.

    One column per trace; rows: P_i and Phat_i; the magnified window on BESS 1's P_1, Phat_1 and
    P_a; E_i and Ehat_i; the magnified window on Ehat_1 and E_a; sum P_i - sum D_i with its bound.
    Every row has the same axes in every column.
    """
    if metrics is None:
        metrics = {label: compute(tr, scenario) for label, tr in traces.items()}
    labels = list(traces)
    cols = len(labels)
    fig = _new_figure(4.4 * cols + 1.8, 12.5)
    axes = fig.subplots(
        5, cols, sharey="row", squeeze=False, height_ratios=(1.25, 0.8, 1.25, 0.8, 1.0)
    )
    first = traces[labels[0]]
    colours = _colours(first.n)
    node1 = first.node_ids[0]
    lo, hi, _ = _power_limits(traces.values())
    z0, z1 = _zoom_window(first.t)
    zoom_span: dict[str, list[float]] = {"power": [], "soc": []}
    zoom_series: dict[str, tuple] = {}
    for label, tr in traces.items():
        w = (tr.t >= z0) & (tr.t <= z1)
        p_a = _live_mean(tr.load, tr.alive)
        e_a = _live_mean(tr.soc, tr.alive)
        p1 = _masked(tr.power[:, 0], tr.alive[:, 0])
        phat1 = _masked(tr.phat[:, 0], tr.alive[:, 0])
        ehat1 = _masked(tr.ehat[:, 0], tr.alive[:, 0])
        zoom_series[label] = (w, p1, phat1, p_a, ehat1, e_a)
        for key, arrays in (("power", (p1, phat1, p_a)), ("soc", (ehat1, e_a))):
            for y in arrays:
                if np.isfinite(y[w]).any():
                    zoom_span[key] += [float(np.nanmin(y[w])), float(np.nanmax(y[w]))]
    bound_max = max(m.bound_mismatch for m in metrics.values())
    for c, label in enumerate(labels):
        tr = traces[label]
        ax_p, ax_pz, ax_e, ax_ez, ax_m = axes[:, c]
        power = _masked(tr.power, tr.alive)
        phat = _masked(tr.phat, tr.alive)
        soc = _masked(tr.soc, tr.alive)
        ehat = _masked(tr.ehat, tr.alive)
        w, p1, phat1, p_a, ehat1, e_a = zoom_series[label]
        for i in range(tr.n):
            ax_p.plot(tr.t, power[:, i], color=colours[i], lw=1.3)
            ax_p.plot(tr.t, phat[:, i], color=colours[i], lw=1.0, ls="--")
            ax_e.plot(tr.t, soc[:, i], color=colours[i], lw=1.5)
            ax_e.plot(tr.t, ehat[:, i], color=colours[i], lw=1.0, ls="--")
        ax_p.plot(tr.t, p_a, color="k", lw=0.9, ls=":")
        ax_e.plot(tr.t, e_a, color="k", lw=0.9, ls=":")
        ax_e.axhline(scenario.a2, color="firebrick", lw=1.0, ls="-.")
        ax_p.set_ylim(lo, hi)
        _note_clip(ax_p, tr, hi)
        _mark_deaths(ax_p, tr, power, colours, label=False)
        _mark_deaths(ax_e, tr, soc, colours, label=False)
        for ax in (ax_p, ax_e):
            ax.axvspan(z0, z1, color="0.5", alpha=0.15, lw=0)
        ax_p.set_title(describe_run(tr))
        # magnified windows
        ax_pz.plot(tr.t[w], p1[w], color=colours[0], lw=1.2, marker=".", ms=2)
        ax_pz.plot(tr.t[w], phat1[w], color=colours[0], lw=1.0, ls="--")
        ax_pz.plot(tr.t[w], p_a[w], color="k", lw=0.9, ls=":")
        ax_ez.plot(tr.t[w], ehat1[w], color=colours[0], lw=1.0, ls="--")
        ax_ez.plot(tr.t[w], e_a[w], color="k", lw=0.9, ls=":")
        for ax, key in ((ax_pz, "power"), (ax_ez, "soc")):
            ax.set_xlim(z0, z1)
            ax.set_facecolor("0.97")
            values = zoom_span[key]
            if values:
                y0, y1 = min(values), max(values)
                pad = max((y1 - y0) * 0.1, 1e-6)
                ax.set_ylim(y0 - pad, y1 + pad)
            ax.set_xlabel(r"time $t$ (h), magnified", fontsize="small")
        ax_pz.set_title(
            f"BESS {node1}: $P_{{{node1}}}$, $\\hat P_{{{node1}}}$, $P_a$", fontsize="small"
        )
        ax_ez.set_title(f"BESS {node1}: $\\hat E_{{{node1}}}$, $E_a$", fontsize="small")
        supply, demand = _supply_demand(tr)
        ax_m.plot(tr.t, supply - demand, color="tab:purple", lw=1.0)
        bound = metrics[label].bound_mismatch
        ax_m.axhspan(-bound, bound, color="tab:green", alpha=0.12, lw=0)
        ax_m.set_yscale("symlog", linthresh=_decade_below(bound_max / 4), linscale=2.0)
        ax_m.set_xlabel(r"time $t$ (h)")
        for ax in (ax_p, ax_e, ax_m):
            ax.set_xlim(tr.t[0], tr.t[-1])
        for ax in axes[:, c]:
            ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel(r"power $P_i$, $\hat P_i$ (1/h)")
    axes[1, 0].set_ylabel("power (1/h)")
    axes[2, 0].set_ylabel(r"SoC $E_i$, $\hat E_i$ (1)")
    axes[3, 0].set_ylabel("SoC (1)")
    axes[4, 0].set_ylabel(r"$\sum P_i - \sum D_i$ (1/h)")
    handles = _node_handles(first, colours) + _style_handles(
        (r"$P_i$, $E_i$ (solid)", {"color": "0.3", "lw": 1.5}),
        (r"$\hat P_i$, $\hat E_i$ (dashed)", {"color": "0.3", "lw": 1.0, "ls": "--"}),
        (r"$P_a$, $E_a$ (live mean)", {"color": "k", "lw": 0.9, "ls": ":"}),
        (f"$a_2$ = {scenario.a2:g}", {"color": "firebrick", "lw": 1.0, "ls": "-."}),
        ("magnified window", {"color": "0.5", "alpha": 0.3, "lw": 6}),
        ("supply - demand", {"color": "tab:purple", "lw": 1.0}),
        (r"$\pm$mismatch bound", {"color": "tab:green", "alpha": 0.3, "lw": 6}),
    )
    _legend_right(axes[0, -1], handles)
    fig.suptitle(
        f"{case_title(scenario)}: estimators side by side (same axes per row; "
        f"magnified {z0:g}-{z1:g} h on BESS {node1})"
    )
    return fig


# ---------------------------------------------------------------------------------------------
# the report


def _relabel(metrics: Metrics, label: str) -> Metrics:
    return dataclasses.replace(metrics, kind=label)


def write_report(
    scenario: Scenario,
    traces: Mapping[str, Trace],
    out_dir: str | Path,
    title: str | None = None,
    notes: Sequence[str] = (),
    formats: Sequence[str] = ("png",),
    judged: Mapping[str, tuple[Metrics, str]] | None = None,
    extra: Sequence[tuple[str, Figure, str]] = (),
) -> Path:
    """Write the figures and ``index.md`` / ``index.html`` to ``out_dir``; return index.md.

    Each figure is written in every format of ``formats`` (of :data:`FORMATS`); the summary
    shows the PNG (or else the SVG) and links the other files.

    ``traces`` maps a label (the estimator kind, or e.g. "ppc (bus)", "linear (reference)") to
    its trace; the first one is the main run (figures 1-4), all of them go into the metrics table
    and, with more than one, into ``comparison.png``. ``judged``: label -> (metrics, verdict)
    already taken for a trace (:mod:`bus_sim.analysis.outcome`: a run log's, so that the report shows
    the figures and verdict ``run`` printed); the other traces are computed here. ``extra``:
    more figures, ``(name, figure, caption)``, after these (a DUT against its reference,
    bus_sim/conformance/figure.py).
    """
    if not traces:
        raise ValueError("write_report needs at least one trace")
    formats = list(dict.fromkeys(f.lower().lstrip(".") for f in formats))
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise ValueError(f"figure format {', '.join(bad) or '(none)'}: use {', '.join(FORMATS)}")
    for label, tr in traces.items():
        if tr.t.size < 2:
            raise ValueError(f"trace {label!r} has {tr.t.size} tick(s): nothing to plot")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    labels = list(traces)
    main_label = labels[0]
    main = traces[main_label]
    judged = dict(judged or {})
    metrics = {
        label: judged[label][0] if label in judged else compute(tr, scenario)
        for label, tr in traces.items()
    }

    from bus_sim.report.event import event_figures  # it uses this module's backend

    run_words = describe_run(main)
    figures: list[tuple[list[str], str]] = []  # (file names, shown one first; caption)
    shown = next((f for f in ("png", "svg") if f in formats), formats[0])
    order = [shown] + [f for f in formats if f != shown]

    def emit(key: str, fig: Figure, caption: str) -> None:
        names = [Path(FIGURES.get(key, f"{key}.png")).with_suffix(f".{f}").name for f in order]
        for name in names:
            _save(fig, out / name)
        figures.append((names, caption))

    emit(
        "soc",
        figure_soc(scenario, main_label, main),
        f"SoC E_i and SoC balance estimates Ê_i of each BESS ({run_words}).",
    )
    emit(
        "power",
        figure_power(scenario, main_label, main),
        f"Power P_i and power sharing estimates P̂_i of each BESS ({run_words}).",
    )
    emit(
        "consensus",
        figure_consensus(scenario, main_label, main),
        f"Consensus errors per edge inside the funnel ±ρ(t), and |ξ_ij| ({run_words}).",
    )
    emit("supply_demand", figure_supply_demand(scenario, main_label, main, metrics[main_label]),
         f"Power supply and demand balance over the live BESSs ({run_words}).")  # fmt: skip
    if len(traces) > 1:
        emit(
            "comparison",
            figure_comparison(scenario, traces, metrics),
            "Comparison: " + ", ".join(labels) + " side by side, with magnified windows.",
        )

    for key, fig, caption in event_figures(traces):  # event-triggered Est: frames, load, funnel
        emit(key, fig, caption)
    for key, fig, caption in extra:
        emit(key, fig, caption)
    verdicts = None
    if judged:
        verdicts = []
        for label in labels:
            if label in judged:
                verdicts.append(judged[label][1])
            else:
                verdicts.append(paper_verdict(metrics[label]))
    table = format_table([_relabel(metrics[label], label) for label in labels], verdicts)
    heading = title or f"bess-hil report: {scenario.name}"
    runs = [
        f"{label}: estimator {tr.kind}, mode {tr.mode}, {tr.n} nodes, "
        f"{tr.t.size} ticks, t = {tr.t[0]:g} .. {tr.t[-1]:.4g} h, "
        f"{len(tr.violations)} funnel escape(s)"
        for label, tr in traces.items()
    ]
    _write_markdown(out / "index.md", heading, scenario, runs, list(notes), table, figures)
    _write_html(out / "index.html", heading, scenario, runs, list(notes), table, figures)
    return out / "index.md"


def _write_markdown(
    path: Path,
    heading: str,
    scenario: Scenario,
    runs: list[str],
    notes: list[str],
    table: str,
    figures: list[tuple[list[str], str]],
) -> None:
    lines = [f"# {heading}", "", f"**Scenario** `{scenario.name}`: {scenario.description}", ""]
    if scenario.source:
        lines += [f"Scenario file: `{scenario.source}`", ""]
    if notes:
        lines += ["## Notes", ""] + [f"- {note}" for note in notes] + [""]
    lines += ["## Runs", ""] + [f"- {run}" for run in runs] + [""]
    lines += ["## Metrics", "", "```text", table, "```", ""]
    lines += ["## Figures", ""]
    for names, caption in figures:
        name, others = names[0], names[1:]
        also = " (" + ", ".join(f"[{n}]({n})" for n in others) + ")" if others else ""
        if name.endswith(".pdf"):
            lines += [f"[{name}]({name}): *{caption}*", ""]
        else:
            lines += [f"![{caption}]({name})", "", f"*{caption}*{also}", ""]
    path.write_text("\n".join(lines), encoding="utf-8")


def _write_html(
    path: Path,
    heading: str,
    scenario: Scenario,
    runs: list[str],
    notes: list[str],
    table: str,
    figures: list[tuple[list[str], str]],
) -> None:
    e = html.escape
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{e(heading)}</title>",
        "<style>body{font-family:sans-serif;max-width:1400px;margin:1em auto;padding:0 1em}"
        "img{max-width:100%}pre{background:#f4f4f4;padding:.6em;overflow-x:auto}</style>",
        "</head><body>",
        f"<h1>{e(heading)}</h1>",
        f"<p><strong>Scenario</strong> <code>{e(scenario.name)}</code>: "
        f"{e(scenario.description)}</p>",
    ]
    if scenario.source:
        parts.append(f"<p>Scenario file: <code>{e(str(scenario.source))}</code></p>")
    if notes:
        parts += ["<h2>Notes</h2>", "<ul>"] + [f"<li>{e(n)}</li>" for n in notes] + ["</ul>"]
    parts += ["<h2>Runs</h2>", "<ul>"] + [f"<li>{e(r)}</li>" for r in runs] + ["</ul>"]
    parts += ["<h2>Metrics</h2>", f"<pre>{e(table)}</pre>", "<h2>Figures</h2>"]
    for names, caption in figures:
        name, others = names[0], names[1:]
        also = "".join(f' <a href="{e(n)}">{e(n)}</a>' for n in others)
        if name.endswith(".pdf"):
            parts.append(f'<p><a href="{e(name)}">{e(name)}</a>: {e(caption)}</p>')
        else:
            parts.append(
                f'<figure><img src="{e(name)}" alt="{e(caption)}">'
                f"<figcaption>{e(caption)}{also}</figcaption></figure>"
            )
    parts.append("</body></html>")
    path.write_text("\n".join(parts) + "\n", encoding="utf-8")


__all__ = [
    "DPI",
    "clip_trace",
    "FIGURES",
    "FORMATS",
    "ZOOM_WINDOW_H",
    "figure_comparison",
    "figure_consensus",
    "figure_power",
    "figure_soc",
    "figure_supply_demand",
    "write_report",
]
