"""The figure of a run on a DC network: bus voltages, losses and the two mismatches.

Read from the log's ``/sim/truth`` (bus_sim/logs/runlog.py): with a ``[network]`` each record
carries ``v_bus`` (V), ``p_ref_w``, ``p_out_w``, ``p_load_w`` per bus, ``p_loss_w`` per line
and, with a physical plant, ``p_loss_batt_w`` (W). A log without a network gives no figure.
Drawn by ``bess-hil report`` beside the paper's figures (:func:`network_figures`, its
``extra``), following bus_sim/report/battery.py.

The two mismatches, both in W: the paper's sum P* - sum D (the set-points against the loads
the nodes measured, each node's 1/h times its bus's base, live nodes; what the metrics and
the verdict judge) and the network's sum p_out - sum p_load (what the converters put on the
network against what the loads draw: the line losses).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure

from bus_sim.mcaplog import iter_json

FIELDS = ("v_bus", "p_out_w", "p_load_w", "p_loss_w")


def read_network(path: str) -> dict[str, np.ndarray] | None:
    """``t`` (h), ``node_ids`` and per tick the network's fields, ``power``, ``load`` (1/h)
    and ``alive`` from the log's ``/sim/truth``; None when the log has no network."""
    keys = (*FIELDS, "power", "load", "alive")
    rows: dict[str, list] = {"t": [], "batt": [], **{k: [] for k in keys}}
    ids = None
    for _, _, rec in iter_json(path, "/sim/truth"):
        if not all(k in rec for k in FIELDS):
            return None
        ids = rec["node_ids"]
        rows["t"].append(rec["t_h"])
        for k in keys:
            rows[k].append(rec[k])
        rows["batt"].append(sum(rec.get("p_loss_batt_w", [])) if "p_loss_batt_w" in rec else np.nan)
    if ids is None:
        return None
    out = {k: np.asarray(v, dtype=bool if k == "alive" else float) for k, v in rows.items()}
    out["node_ids"] = np.asarray(ids, dtype=int)
    return out


def mismatches(data: dict[str, np.ndarray], base_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the paper's sum P* - sum D, the network's sum p_out - sum p_load) per tick, W."""
    alive = data["alive"]
    paper = (np.where(alive, data["power"] - data["load"], 0.0) * base_w).sum(axis=1)
    network = data["p_out_w"].sum(axis=1) - data["p_load_w"].sum(axis=1)
    return paper, network


def figure_network(data: dict[str, np.ndarray], spec: Any, title: str) -> Figure:
    """Bus voltages against the limits, the losses, and the two mismatches, against time."""
    fig = Figure(figsize=(9.0, 8.0), layout="constrained")
    ax_v, ax_l, ax_m = fig.subplots(3, 1, sharex=True)
    t = data["t"]
    ids = data["node_ids"]
    colours = colormaps["tab10" if ids.size <= 10 else "tab20"]
    for i, nid in enumerate(ids):
        ax_v.plot(t, data["v_bus"][:, i], color=colours(i % colours.N), lw=1.2, label=f"bus {nid}")
    for v, style in ((spec.v_nom, ":"), (spec.v_min, "--"), (spec.v_max, "--")):
        ax_v.axhline(v, color="0.4", lw=0.9, ls=style)
    ax_v.set_ylabel("bus voltage $V_i$ (V); limits dashed")
    line = data["p_loss_w"].sum(axis=1)
    ax_l.plot(t, np.maximum(line, 1e-12), color="C0", lw=1.3, label="lines")
    if np.isfinite(data["batt"]).any():
        ax_l.plot(t, np.maximum(data["batt"], 1e-12), color="C3", lw=1.3,
                  label="batteries (R0, RC)")  # fmt: skip
    ax_l.set_yscale("log")
    ax_l.set_ylabel("losses (W)")
    ax_l.legend(loc="upper right", fontsize="small")
    base = np.array([b.base_w for b in spec.buses], dtype=float)
    paper, network = mismatches(data, base)
    ax_m.plot(t, paper, color="C1", lw=1.3, label=r"paper: $\sum P^*_i - \sum D_i$")
    ax_m.plot(t, network, color="C2", lw=1.3,
              label=r"network: $\sum p_{out} - \sum p_{load}$ (line losses)")  # fmt: skip
    ax_m.set_yscale("symlog", linthresh=1e-3)
    ax_m.set_ylabel("mismatch (W)")
    ax_m.set_xlabel("time $t$ (h)")
    ax_m.legend(loc="upper right", fontsize="small")
    ax_v.set_title(title)
    for ax in (ax_v, ax_l, ax_m):
        ax.grid(alpha=0.3)
    ax_m.set_xlim(t[0], t[-1])
    ax_v.legend(loc="lower left", fontsize="x-small", ncols=min(6, ids.size))
    return fig


def network_figures(path: str, scenario: Any) -> list[tuple[str, Figure, str]]:
    """``bess-hil report``'s extra figure of a log on a DC network (none without one)."""
    spec = getattr(scenario, "network", None)
    data = read_network(path) if spec is not None else None
    if data is None or data["t"].size < 2:
        return []
    fig = figure_network(data, spec, f"{scenario.name}: the DC network")
    caption = (
        "Bus voltages against the stated limits; the losses in the lines and in the batteries; "
        "the paper's mismatch sum P* - sum D (set-points against loads, W) and the network's "
        "sum p_out - sum p_load (converters against loads: the line losses), from /sim/truth."
    )
    return [("network", fig, caption)]
