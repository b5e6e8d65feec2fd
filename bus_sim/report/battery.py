"""The figure of a physical plant's run: terminal voltage against OCV, and current, per BESS.

Read from the log's ``/sim/truth`` (bus_sim/logs/runlog.py): with a physical plant
(``[plant] model = "thevenin"``) each record carries ``voltage``, ``ocv`` and ``current``; a
log of the ideal plant has none and gives no figure. Drawn by ``bess-hil report`` beside the
paper's figures (:func:`battery_figures`, its ``extra``).
"""

from __future__ import annotations

import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure

from bus_sim.mcaplog import iter_json

FIELDS = ("voltage", "ocv", "current")


def read_battery(path: str) -> dict[str, np.ndarray] | None:
    """``t`` (h), ``node_ids`` and, per tick and node, ``voltage``, ``ocv`` (V) and ``current``
    (A) from the log's ``/sim/truth``; None when the log has no physical plant."""
    rows: dict[str, list] = {"t": [], **{k: [] for k in FIELDS}}
    soc_rows: dict[str, list] = {"soc": [], "soc_measured": []}
    ids = None
    for _, _, rec in iter_json(path, "/sim/truth"):
        if not all(k in rec for k in FIELDS):
            return None
        if "soc_measured" in rec:
            soc_rows["soc"].append(rec["soc"])
            soc_rows["soc_measured"].append(rec["soc_measured"])
        ids = rec["node_ids"]
        rows["t"].append(rec["t_h"])
        for k in FIELDS:
            rows[k].append(rec[k])
    if ids is None:
        return None
    out = {k: np.asarray(v, dtype=float) for k, v in rows.items()}
    out["node_ids"] = np.asarray(ids, dtype=int)
    if soc_rows["soc_measured"]:  # [sensors]: true against estimated SoC
        out["soc"] = np.asarray(soc_rows["soc"], dtype=float)
        out["soc_measured"] = np.asarray(
            [[np.nan if x is None else x for x in r] for r in soc_rows["soc_measured"]], dtype=float
        )
    return out


def figure_battery(data: dict[str, np.ndarray], title: str) -> Figure:
    """Voltage V_i (solid) and OCV_i (dotted), current I_i, per BESS, against time; with
    ``[sensors]`` also the true SoC (solid) against the node's own estimate (dashed)."""
    with_soc = "soc_measured" in data
    fig = Figure(figsize=(9.0, 8.5 if with_soc else 6.0), layout="constrained")
    axes = fig.subplots(3 if with_soc else 2, 1, sharex=True)
    ax_v, ax_i = axes[0], axes[1]
    t = data["t"]
    ids = data["node_ids"]
    colours = colormaps["tab10" if ids.size <= 10 else "tab20"]
    for i, nid in enumerate(ids):
        c = colours(i % colours.N)
        ax_v.plot(t, data["voltage"][:, i], color=c, lw=1.4, label=f"BESS {nid}")
        ax_v.plot(t, data["ocv"][:, i], color=c, lw=1.0, ls=":")
        ax_i.plot(t, data["current"][:, i], color=c, lw=1.2)
        if with_soc:
            axes[2].plot(t, data["soc"][:, i], color=c, lw=1.4)
            axes[2].plot(t, data["soc_measured"][:, i], color=c, lw=1.0, ls="--")
    if with_soc:
        axes[2].set_ylabel("SoC $E_i$ (solid), node's estimate (dashed)")
        axes[2].grid(alpha=0.3)
    ax_v.set_ylabel("pack voltage $V_i$ (solid), OCV (dotted) (V)")
    ax_i.set_ylabel("current $I_i$ (A, + discharge)")
    axes[-1].set_xlabel("time $t$ (h)")
    ax_v.set_title(title)
    for ax in (ax_v, ax_i):
        ax.grid(alpha=0.3)
    ax_i.set_xlim(t[0], t[-1])
    ax_v.legend(loc="upper right", fontsize="small", ncols=min(4, ids.size))
    return fig


def battery_figures(path: str, name: str) -> list[tuple[str, Figure, str]]:
    """``bess-hil report``'s extra figure of a physical plant's log (none for the ideal)."""
    data = read_battery(path)
    if data is None or data["t"].size < 2:
        return []
    fig = figure_battery(data, f"{name}: terminal voltage, OCV and current per BESS")
    caption = (
        "Terminal voltage V_i against OCV_i, and current I_i (positive on discharge), per "
        "BESS, from the plant's ground truth (/sim/truth)."
    )
    if "soc_measured" in data:
        caption += " Below: the true SoC against the node's own estimate (its Soc frames)."
    return [("battery", fig, caption)]
