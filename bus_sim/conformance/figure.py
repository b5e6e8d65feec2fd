"""``bess-hil report`` of a ``sim --dut`` log: the DUT against the reference, one figure.

:func:`dut_figures` reads the log's DUT verdicts and the reference's series
(``/dut/verdict``, ``/dut/reference``: :mod:`bus_sim.conformance.verdict`) and the DUTs' own
values as the simulator took them (``/signals/Est/<n>``, ``/signals/Cmd/<n>``), and draws
``dut.png``: PowerEstimate, SocEstimate and PowerSetpoint of each DUT (solid) and of its
reference (dashed) over time, and |DUT - reference| per signal on a log axis with the
tolerance as a line. A log without a DUT verdict gives no figure.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from bus_sim.conformance.verdict import read_log
from bus_sim.logs.runlog import signal_topic

if TYPE_CHECKING:
    from matplotlib.figure import Figure

SIGNALS = (("Est", "PowerEstimate", "1/h"), ("Est", "SocEstimate", "1"),
           ("Cmd", "PowerSetpoint", "1/h"))  # fmt: skip


def _own_values(path: str, nodes: list[int]) -> dict[int, dict[str, dict[int, float]]]:
    from bus_sim.mcaplog import iter_json

    topics = {signal_topic(kind, n): (kind, n) for n in nodes for kind in ("Est", "Cmd")}
    out: dict[int, dict[str, dict[int, float]]] = {n: {} for n in nodes}
    for topic, _, rec in iter_json(path, list(topics)):
        kind, n = topics[topic]
        for k, name, _ in SIGNALS:
            if k == kind and rec.get(name) is not None:
                out[n].setdefault(name, {})[int(rec["tick"])] = float(rec[name])
    return out


def dut_figures(path: str, scenario) -> tuple[list[tuple[str, Figure, str]], list[str]]:
    """``([("dut", figure, caption)], notes)`` of the log at ``path``; nothing without DUTs."""
    verdicts, ref = read_log(path)
    if not verdicts:
        return [], []
    from matplotlib.figure import Figure

    nodes = [v.node for v in verdicts]
    own = _own_values(path, nodes)
    period_h = scenario.timing.period_h
    fig = Figure(figsize=(11.0, 8.5), layout="constrained")
    axes = fig.subplots(4, 1, sharex=True)
    colours = [f"C{i}" for i in range(len(nodes))]
    for v, colour in zip(verdicts, colours):
        n = v.node
        for ax, (_, name, unit) in zip(axes, SIGNALS):
            for series, style, who in ((own[n].get(name, {}), "-", "DUT"),
                                       (ref.get(n, {}).get(name, {}), "--", "reference")):  # fmt: skip
                ticks = sorted(series)
                ax.plot(np.array(ticks) * period_h, [series[k] for k in ticks], style,
                        color=colour, lw=1.2, label=f"node {n} {who}")  # fmt: skip
            ax.set_ylabel(f"{name} ({unit})")
        for name, marker in zip((s[1] for s in SIGNALS), ("o", "s", "^")):
            mine, theirs = own[n].get(name, {}), ref.get(n, {}).get(name, {})
            ticks = sorted(set(mine) & set(theirs))
            diff = np.array([abs(mine[k] - theirs[k]) for k in ticks])
            shown = np.where(diff > 0, diff, np.nan)  # a zero difference has no log
            axes[3].plot(np.array(ticks) * period_h, shown, marker, ms=2.5, color=colour,
                         label=f"node {n} {name}")  # fmt: skip
        axes[3].axhline(v.tolerance, color=colour, ls=":", lw=1.0)
    axes[3].set_yscale("log")
    axes[3].set_ylabel("|DUT - reference|")
    axes[3].set_xlabel("t (h)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    words = "; ".join(f"node {v.node} {'PASS' if v.ok else 'FAIL'}" for v in verdicts)
    fig.suptitle(f"{scenario.name}: devices under test against the reference node ({words})")
    caption = (
        "Each DUT's Est and Cmd (solid) against the reference node run in shadow (dashed), and "
        "|DUT - reference| with the tolerance (dotted; a difference of 0 is not drawn)."
    )
    return [("dut", fig, caption)], [v.headline() for v in verdicts]
