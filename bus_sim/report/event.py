"""The figures of event-triggered Est in ``bess-hil report`` (docs/event_triggered.md).

Given the report's traces, at least one of them event-triggered (:attr:`Trace.est_sent`) and
usually its periodic counterpart beside it:

``frames.png``    Est frames sent per node over time (cumulative), each run in its panel
``bus_load.png``  offered load of the inter-node channel per tick (exact stuffing, from the
                  simulated bus's ``/sim/bus``), with the mean and the worst tick
``funnel.png``    the SoC consensus errors per edge inside +-rho(t), and max |xi| per channel

:func:`event_figures` returns them for :func:`bus_sim.report.figures.write_report` to save.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from bus_sim.logs.trace import Trace

#: File names of the event-triggered figures (with the report's own).
EVENT_FIGURES = {"frames": "frames.png", "bus_load": "bus_load.png", "funnel": "funnel.png"}
#: Nodes drawn one by one in the frames figure; beyond, their mean and range only.
MAX_NODE_LINES = 32
#: Figure resolution, as the report's other figures.
DPI = 110


def est_frames(trace: Trace) -> np.ndarray:
    """(K, n) Est frames each node sent at each tick: the trigger's record, or (periodic)
    one per tick of a live node."""
    return trace.alive.astype(int) if trace.est_sent is None else trace.est_sent.astype(int)


def _figure(width: float, height: float, rows: int, cols: int):
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(rows, cols, squeeze=False)


def figure_frames(traces: Mapping[str, Trace]) -> Figure:
    fig, axes = _figure(5.0 * len(traces), 3.6, 1, len(traces))
    for ax, (label, tr) in zip(axes[0], traces.items()):
        cum = np.cumsum(est_frames(tr), axis=0)
        if tr.n <= MAX_NODE_LINES:
            for i, nid in enumerate(tr.node_ids):
                ax.plot(tr.t, cum[:, i], lw=0.9, label=f"node {nid}")
            if tr.n <= 12:
                ax.legend(fontsize=7, ncol=2)
        else:
            ax.fill_between(tr.t, cum.min(axis=1), cum.max(axis=1), alpha=0.3, label="range")
            ax.plot(tr.t, cum.mean(axis=1), lw=1.2, label="mean over nodes")
            ax.legend(fontsize=7)
        total = int(cum[-1].sum())
        ax.set_title(f"{label}: {total:,} Est frames", fontsize=9)
        ax.set_xlabel("t (h)")
        ax.set_ylabel("Est frames sent (cumulative)")
        ax.grid(alpha=0.3)
    return fig


def figure_bus_load(traces: Mapping[str, Trace]) -> Figure:
    fig, axes = _figure(9.0, 3.6, 1, 1)
    ax = axes[0][0]
    for label, tr in traces.items():
        if tr.bus_offered is None:
            continue
        load = 100.0 * tr.bus_offered
        ax.plot(
            tr.t, load, lw=0.6, label=f"{label}: mean {load.mean():.1f} %, worst {load.max():.1f} %"
        )
    ax.axhline(100.0, color="k", lw=0.8, ls="--")
    ax.set_xlabel("t (h)")
    ax.set_ylabel("offered load per tick (%)")
    ax.set_title("inter-node channel: wire time of the frames offered per tick / slot "
                 "(exact stuffing)", fontsize=9)  # fmt: skip
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def figure_funnel(traces: Mapping[str, Trace]) -> Figure:
    fig, axes = _figure(5.0 * len(traces), 6.4, 2, len(traces))
    for col, (label, tr) in enumerate(traces.items()):
        ax = axes[0][col]
        pos = {nid: i for i, nid in enumerate(tr.node_ids)}
        for a, b in tr.edges[: MAX_NODE_LINES * 2]:
            ia, ib = pos[a], pos[b]
            on = tr.alive[:, ia] & tr.alive[:, ib]
            ax.plot(tr.t, np.where(on, tr.ehat[:, ia] - tr.ehat[:, ib], np.nan), lw=0.6)
        ax.plot(tr.t, tr.rho_soc, "k--", lw=0.8, label="±ρ(t)")
        ax.plot(tr.t, -tr.rho_soc, "k--", lw=0.8)
        top = float(np.nanmax(tr.rho_soc[tr.t >= min(1.0, tr.t[-1])])) * 1.5
        ax.set_ylim(-top, top)
        ax.set_title(f"{label}: Ê_i - Ê_j per edge", fontsize=9)
        ax.set_xlabel("t (h)")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        ax = axes[1][col]
        ax.plot(tr.t, tr.xi_power.max(axis=1, initial=0.0), lw=0.8, label="power")
        ax.plot(tr.t, tr.xi_soc.max(axis=1, initial=0.0), lw=0.8, label="SoC")
        ax.axhline(1.0, color="k", lw=0.8, ls="--")
        ax.set_ylim(0.0, 1.2)
        ax.set_title(f"{label}: max over edges |ξ| ({len(tr.violations)} escapes)", fontsize=9)
        ax.set_xlabel("t (h)")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    return fig


def event_figures(traces: Mapping[str, Trace]) -> list[tuple[str, Figure, str]]:
    """(key of :data:`EVENT_FIGURES`, figure, caption) when a trace is event-triggered."""
    if all(tr.est_sent is None for tr in traces.values()):
        return []
    names = ", ".join(traces)
    out = [
        ("frames", figure_frames(traces), f"Est frames sent per node over time ({names})."),
        ("funnel", figure_funnel(traces), f"SoC consensus errors in the funnel ±ρ(t) and max |ξ| per channel ({names})."),
    ]  # fmt: skip
    if any(tr.bus_offered is not None for tr in traces.values()):
        fig = figure_bus_load(traces)
        out.insert(
            1, ("bus_load", fig, f"Offered load per tick of the inter-node channel ({names}).")
        )
    return out
