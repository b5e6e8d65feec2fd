"""Heat maps and a Markdown summary of a campaign table: :func:`write_maps`.

The table describes itself (:mod:`bus_sim.campaign.columns`): its parameter columns are the
varied fields. The last two that vary are the map's axes (x the last), the others make one
panel per combination; several rows in a cell (replicates, samples) show their worst case (the
largest metric; the funnel held only if it held in every row). Each map is coloured by one
metric on a log scale, with the paper's bound as a contour: |xi| = 1 (the funnel, (5)-(7)) on
``max_xi``, the steady-state bounds (10) and (13) on ``err_power`` and ``err_soc``; with the
metric ``stability_period_s`` and the period on the x axis, the loader's explicit-integration
estimate is the dashed line where period = estimate. The summary gives, per panel and row, the
largest x up to which the funnel held (and the bounds), beside the estimate when there is one.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

from bus_sim.campaign.columns import METRICS, split
from bus_sim.campaign.table import read_table
from dbc.errors import BessHilError

#: metric -> (label, bound column or None for |xi| = 1, bound's name)
MAPPED = {
    "max_xi": ("max |xi|", None, "|xi| = 1 (funnel)"),
    "err_soc": ("max |Ehat - Ea| (settled)", "bound_soc", "bound (13)"),
    "err_power": ("max |Phat - Pa| (settled), 1/h", "bound_power", "bound (10)"),
}
PERIOD = "timing.period_s"


def _num(v: Any) -> float:
    if isinstance(v, bool) or v is None:
        return math.nan
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _sort_key(v: Any):
    return (
        (0, float(v), "")
        if isinstance(v, (int, float)) and not isinstance(v, bool)
        else (1, 0.0, str(v))
    )


def _label(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


class _Cells:
    """The table as cells (panel, y, x) -> rows."""

    def __init__(self, rows: list[dict[str, Any]], params: list[str]) -> None:
        varying = [p for p in params if len({_label(r.get(p)) for r in rows}) > 1]
        if not varying:
            raise BessHilError("the campaign table varies no field: nothing to map")
        self.x = varying[-1]
        self.y = varying[-2] if len(varying) > 1 else None
        self.panels = varying[:-2]
        self.xs = sorted({r.get(self.x) for r in rows}, key=_sort_key)
        self.ys = sorted({r.get(self.y) for r in rows}, key=_sort_key) if self.y else [None]
        combos = [sorted({r.get(p) for r in rows}, key=_sort_key) for p in self.panels]
        self.panel_values = list(itertools.product(*combos)) if combos else [()]
        self.cells: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
        for r in rows:
            panel = tuple(r.get(p) for p in self.panels)
            self.cells[(panel, r.get(self.y) if self.y else None, r.get(self.x))].append(r)

    def panel_title(self, panel: tuple) -> str:
        return ", ".join(f"{p} = {_label(v)}" for p, v in zip(self.panels, panel)) or ""

    def worst(self, panel: tuple, metric: str) -> list[list[float]]:
        out = []
        for y in self.ys:
            row = []
            for x in self.xs:
                vals = [_num(r.get(metric)) for r in self.cells.get((panel, y, x), [])]
                vals = [v for v in vals if not math.isnan(v)]
                row.append(max(vals) if vals else math.nan)
            out.append(row)
        return out

    def held(self, panel: tuple, y: Any, x: Any, bounds: bool) -> bool | None:
        rows = self.cells.get((panel, y, x), [])
        if not rows or any(str(r.get("verdict", "")).startswith("error") for r in rows):
            return None
        if bounds:
            return all(str(r.get("verdict", "")).startswith("within") for r in rows)
        return all(r.get("funnel_held") is True or _num(r.get("max_xi")) < 1.0 for r in rows)


def _draw(cells: _Cells, metric: str, rows: list[dict], out_dir: Path, name: str, formats):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.colors import LogNorm
    from matplotlib.lines import Line2D

    label, bound_col, bound_name = MAPPED[metric]
    n = len(cells.panel_values)
    fig, axes = plt.subplots(1, n, figsize=(1.2 + 0.55 * len(cells.xs) * n + 1.0, 1.6 + 0.45 * len(cells.ys)),
                             squeeze=False, constrained_layout=True)  # fmt: skip
    grids = [np.array(cells.worst(p, metric), dtype=float) for p in cells.panel_values]
    finite = np.concatenate([g[np.isfinite(g) & (g > 0)] for g in grids]) if grids else np.array([])
    norm = LogNorm(vmin=float(finite.min()), vmax=float(finite.max())) if finite.size else None
    mesh = None
    for ax, panel, grid in zip(axes[0], cells.panel_values, grids):
        masked = np.ma.masked_invalid(grid)
        mesh = ax.pcolormesh(np.arange(len(cells.xs) + 1) - 0.5, np.arange(len(cells.ys) + 1) - 0.5,
                             masked, norm=norm, cmap="viridis", shading="flat")  # fmt: skip
        ax.set_facecolor("0.85")  # no value: an error or not computed
        for (i, j), v in np.ndenumerate(grid):
            if math.isfinite(v):
                ax.text(j, i, f"{v:.2g}", ha="center", va="center", fontsize=6,
                        color="white" if norm is None or norm(v) < 0.6 else "black")  # fmt: skip
        handles = []
        if bound_col is None:
            ratio = grid
        else:
            bounds = np.array(cells.worst(panel, bound_col), dtype=float)
            ratio = grid / bounds
        if len(cells.xs) > 1 and len(cells.ys) > 1 and np.isfinite(ratio).sum() > 3:
            with np.errstate(invalid="ignore", divide="ignore"):
                ax.contour(np.arange(len(cells.xs)), np.arange(len(cells.ys)),
                           np.log(np.ma.masked_invalid(ratio)), levels=[0.0], colors="red",
                           linewidths=1.6)  # fmt: skip
            handles.append(Line2D([], [], color="red", label=bound_name))
        if cells.x == PERIOD and "stability_period_s" in rows[0]:
            est = np.array(cells.worst(panel, "stability_period_s"), dtype=float)
            xs = np.array([_num(x) for x in cells.xs])[None, :]
            with np.errstate(invalid="ignore", divide="ignore"):
                r = np.log(xs / est)
            if len(cells.ys) > 1 and np.isfinite(r).all():
                ax.contour(np.arange(len(cells.xs)), np.arange(len(cells.ys)), r, levels=[0.0],
                           colors="white", linestyles="dashed", linewidths=1.6)  # fmt: skip
                handles.append(Line2D([], [], color="white", ls="--", label="loader's estimate"))
        ax.set_xticks(range(len(cells.xs)), [_label(x) for x in cells.xs], fontsize=7, rotation=45)
        ax.set_yticks(range(len(cells.ys)), [_label(y) for y in cells.ys], fontsize=7)
        ax.set_xlabel(cells.x)
        if cells.y:
            ax.set_ylabel(cells.y)
        if not handles:
            ax.set_title(cells.panel_title(panel), fontsize=8)
        if handles:
            leg = ax.legend(handles=handles, fontsize=7, loc="lower center", ncol=2,
                            bbox_to_anchor=(0.5, 1.0), framealpha=1.0,
                            title=cells.panel_title(panel) or None, title_fontsize=8)  # fmt: skip
            leg.get_frame().set_facecolor("0.6")
    if mesh is not None and norm is not None:
        fig.colorbar(mesh, ax=axes[0].tolist(), label=label, shrink=0.9)
    return _save(fig, out_dir, f"{name}_{metric}", formats)


def _save(fig, out_dir: Path, stem: str, formats) -> list[Path]:
    """Write ``fig`` as ``<stem>.<fmt>`` for every format, close it; the paths written."""
    import matplotlib.pyplot as plt

    paths = []
    for fmt in formats:
        path = out_dir / f"{stem}.{fmt}"
        fig.savefig(path, dpi=130)
        paths.append(path)
    plt.close(fig)
    return paths


def _limits(cells: _Cells, rows: list[dict]) -> list[str]:
    """Per panel and y value: the largest x up to which the funnel (and the bounds) held."""
    has_est = cells.x == PERIOD and "stability_period_s" in rows[0]

    def largest(panel, y, bounds):
        best = None
        for x in cells.xs:
            ok = cells.held(panel, y, x, bounds)
            if not ok:
                return best, x
            best = x
        return best, None

    head = [*cells.panels, cells.y or "", f"funnel held up to {cells.x}", "first escape at",
            "all bounds held up to"]  # fmt: skip
    if has_est:
        head += ["loader's estimate", "measured / estimate"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for panel in cells.panel_values:
        for y in cells.ys:
            held, broke = largest(panel, y, False)
            bounded, _ = largest(panel, y, True)
            cell = [*(_label(v) for v in panel), _label(y) if cells.y else "",
                    "none" if held is None else _label(held), "-" if broke is None else _label(broke),
                    "none" if bounded is None else _label(bounded)]  # fmt: skip
            if has_est:
                ests = [_num(r.get("stability_period_s")) for x in cells.xs
                        for r in cells.cells.get((panel, y, x), [])]  # fmt: skip
                est = min(ests) if ests else math.nan
                cell.append(f"{est:.3g}")
                cell.append("-" if held is None else f"{_num(held) / est:.2f}")
            lines.append("| " + " | ".join(cell) + " |")
    return lines


#: Beyond this many distinct values on an axis (random samples) a map is a scatter plot.
MAX_CELLS = 24


def _scatter(cells: _Cells, metric: str, rows: list[dict], out_dir: Path, name: str, formats):
    """Sampled fields: one marker per point, coloured by ``metric``, ringed red over its bound."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    label, bound_col, bound_name = MAPPED[metric]
    n = len(cells.panel_values)
    fig, axes = plt.subplots(1, n, figsize=(4.5 * n + 1.0, 4.0), squeeze=False,
                             constrained_layout=True)  # fmt: skip
    vals = [_num(r.get(metric)) for r in rows]
    pos = [v for v in vals if math.isfinite(v) and v > 0]
    norm = LogNorm(vmin=min(pos), vmax=max(pos)) if pos else None
    sc = None
    for ax, panel in zip(axes[0], cells.panel_values):
        mine = [r for r in rows if tuple(r.get(p) for p in cells.panels) == panel]
        xs = [_num(r.get(cells.x)) for r in mine]
        ys = [_num(r.get(cells.y)) if cells.y else 0.0 for r in mine]
        cs = [_num(r.get(metric)) for r in mine]
        over = [
            c >= (1.0 if bound_col is None else _num(r.get(bound_col))) for c, r in zip(cs, mine)
        ]
        sc = ax.scatter(xs, ys, c=cs, norm=norm, cmap="viridis", s=28,
                        edgecolors=["red" if o else "none" for o in over], linewidths=1.2)  # fmt: skip
        ax.set_xlabel(cells.x)
        if cells.y:
            ax.set_ylabel(cells.y)
        ax.set_title((cells.panel_title(panel) + "; " if panel else "") + f"red ring: over {bound_name}",
                     fontsize=8)  # fmt: skip
    if sc is not None and norm is not None:
        fig.colorbar(sc, ax=axes[0].tolist(), label=label, shrink=0.9)
    return _save(fig, out_dir, f"{name}_{metric}", formats)


def write_maps(
    table: str | Path, out_dir: str | Path, *, formats=("png",), title: str | None = None
) -> Path:
    """Draw the maps of campaign ``table`` into ``out_dir``; returns the summary (index.md)."""
    from bus_sim.optional import require

    require("matplotlib", "matplotlib", "bess-hil report (the maps)")
    cols, rows = read_table(table)
    if not rows:
        raise BessHilError(f"{table}: the campaign table has no rows")
    if "key" not in cols or "verdict" not in cols:
        raise BessHilError(f"{table}: not a campaign table (no key/verdict columns)")
    params, metrics = split(cols)
    cells = _Cells(rows, params)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise BessHilError(f"-o {out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    name = str(rows[0].get("campaign") or Path(table).stem)
    figures = []
    sampled = max(len(cells.xs), len(cells.ys)) > MAX_CELLS
    for metric in MAPPED:
        if metric in metrics:
            figures += (_scatter if sampled else _draw)(cells, metric, rows, out, name, formats)
    verdicts = Counter(
        "error" if str(r["verdict"]).startswith("error")
        else "outside bounds" if str(r["verdict"]).startswith("outside")
        else "within bounds"
        for r in rows
    )  # fmt: skip
    walls = [_num(r.get("wall_s")) for r in rows]
    workers = {r.get("worker") for r in rows}
    lines = [
        f"# {title or f'Campaign {name}'}",
        "",
        f"Table `{Path(table).name}`: {len(rows)} points, mode {rows[0].get('mode')}, "
        f"{sum(w for w in walls if math.isfinite(w)):.1f} s of point wall time on "
        f"{len(workers)} worker process(es); versions {rows[0].get('versions')}.",
        "",
        "Verdicts: " + ", ".join(f"{k} {v}" for k, v in sorted(verdicts.items())) + ".",
        "",
        f"Axes: x = `{cells.x}`" + (f", y = `{cells.y}`" if cells.y else "")
        + (f"; one panel per {', '.join(f'`{p}`' for p in cells.panels)}" if cells.panels else "")
        + ". A cell with several points shows the worst. Metrics: "
        + "; ".join(f"`{m}` {METRICS[m][0]}" for m in metrics) + ".",
        "",
        "## Limits",
        "",
        *(["(sampled fields: see the maps)"] if sampled else _limits(cells, rows)),
        "",
        "## Maps",
        "",
    ]  # fmt: skip
    lines += [f"![{p.stem}]({p.name})" for p in figures if p.suffix == f".{formats[0]}"]
    index = out / "index.md"
    index.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return index
