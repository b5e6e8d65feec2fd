"""The printed summary of ``bess-hil run``: readable at 127 nodes.

Per-node figures (a2 reach times, receiver drops, real-time jitter and Cmd timing) are shown as
min / median / max with the extreme nodes named; ``--per-node`` prints the full per-node tables
(the metrics table with every node's a2 time, the real-time table one row per node). Runs of at
most :data:`PER_NODE_MAX` nodes print the full tables anyway (they fit a terminal line).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from hil_scenarios.model import Scenario

#: Up to this many nodes the per-node tables are printed in full.
PER_NODE_MAX = 8
A2_ROW = "a2 reached at (h)"


def _fmt(value: float, spec: str) -> str:
    if spec.endswith("d") and not float(value).is_integer():
        return f"{value:.1f}"  # the median of an even count of integers
    return format(int(value) if spec.endswith("d") else value, spec)


def spread(values: Mapping[int, float], spec: str = ".3f", unit: str = "") -> str:
    """``min X (node i) / median Y / max Z (node j)`` over the nodes' finite values."""
    finite = {nid: v for nid, v in values.items() if v is not None and math.isfinite(v)}
    missing = len(values) - len(finite)
    if not finite:
        return "n/a"
    order = sorted(finite, key=lambda nid: (finite[nid], nid))
    vals = [finite[nid] for nid in order]
    mid = len(vals) // 2
    median = vals[mid] if len(vals) % 2 else (vals[mid - 1] + vals[mid]) / 2
    lo, hi = order[0], order[-1]
    out = (
        f"min {_fmt(finite[lo], spec)}{unit} (node {lo}) / median {_fmt(median, spec)}{unit}"
        f" / max {_fmt(finite[hi], spec)}{unit} (node {hi})"
    )
    if missing:
        out += f"; {missing} node(s) n/a"
    return out


def metrics_table(metrics, trace, per_node: bool = False, verdict: str | None = None) -> str:
    """:func:`bus_sim.analysis.metrics.format_table` of one run, its a2 row summarised unless
    ``per_node`` or a small network; ``verdict``: the verdict cell (default: the paper's
    checks of ``metrics`` alone)."""
    from bus_sim.analysis.metrics import format_table

    verdicts = None if verdict is None else [verdict]
    live = [nid for nid, a in zip(trace.node_ids, trace.alive[-1]) if a]
    if per_node or len(live) <= PER_NODE_MAX:
        return format_table([metrics], verdicts)
    table = format_table([metrics], verdicts)
    first = table.splitlines()[0]  # "estimator" padded to the label column, then the value
    col = len(first) - len(first[len("estimator") :].lstrip())
    row = A2_ROW.ljust(col) + spread(dict(zip(live, metrics.reach_times_h)))
    # the a2 row (one figure per node) becomes its spread; the columns it widened shrink back
    lines = [row if line.startswith(A2_ROW) else line.rstrip() for line in table.splitlines()]
    width = max(len(line) for line in lines if not set(line) <= {"-"})
    return "\n".join("-" * width if set(line) <= {"-"} else line for line in lines)


def drops_line(node_drops: Mapping[int, Counter], per_node: bool = False) -> str | None:
    """Frames the nodes' checkers dropped: totals by reason and the spread over the nodes."""
    if not node_drops or not any(sum(c.values()) for c in node_drops.values()):
        return None
    reasons: Counter = Counter()
    for c in node_drops.values():
        reasons.update(c)
    totals = {nid: sum(c.values()) for nid, c in node_drops.items()}
    why = ", ".join(f"{k} {v}" for k, v in sorted(reasons.items()))
    line = f"dropped by the nodes: {why}; per node {spread(totals, 'd')}"
    if per_node or len(totals) <= PER_NODE_MAX:
        line += "\n  " + ", ".join(
            f"node {nid}: {totals[nid]}" for nid in sorted(totals) if totals[nid]
        )
    return line


def realtime_lines(report, per_node: bool = False) -> str:
    """The real-time figures: the full table (``per_node`` or a small network) or spreads."""
    if per_node or len(report.nodes) <= PER_NODE_MAX:
        return report.format()

    def trio(d) -> str:
        return " / ".join("n/a" if math.isnan(d[k]) else f"{d[k]:.2f}" for k in d)

    nodes = report.nodes
    timer_p99 = {
        nid: (math.nan if r.timer is None else r.timer["jitter_ms"]["p99"])
        for nid, r in nodes.items()
    }
    lines = [
        f"real time: x{report.time_scale:g}, simulator period {report.tick_wall_s * 1e3:g} ms "
        f"wall; simulator jitter p50/p99/max {trio(report.sim_jitter())} ms, "
        f"{report.sim_late} firings late",
        f"  {report.silence_line()}",
        f"  node timer jitter p99: {spread(timer_p99, '.2f', ' ms')}",
        "  Cmd arrival jitter p99: "
        + spread({nid: report.arrival_jitter(nid)["p99"] for nid in nodes}, ".2f", " ms"),
        f"  Cmd on time: {spread({nid: r.on_time for nid, r in nodes.items()}, 'd')}",
        f"  Cmd late: {spread({nid: r.late for nid, r in nodes.items()}, 'd')}",
        f"  Cmd missed: {spread({nid: r.missed for nid, r in nodes.items()}, 'd')}",
        "  timer ticks skipped: "
        + spread(
            {
                nid: (math.nan if r.timer is None else r.timer["skipped"])
                for nid, r in nodes.items()
            },
            ".0f",
        ),
        "  deadline misses (late answers + ticks skipped): "
        + spread(
            {
                nid: (math.nan if r.deadline_misses is None else r.deadline_misses)
                for nid, r in nodes.items()
            },
            ".0f",
        ),
        "  max |xi|: "
        + spread({nid: (math.nan if r.max_xi is None else r.max_xi) for nid, r in nodes.items()}),
    ]
    return "\n".join(lines)


def load_line(scenario: Scenario) -> str:
    """Bus load of the run's traffic at the scenario's bitrate, at the DBC's 100 ms tick."""
    from bus_sim.busload import scenario_load

    bitrate = scenario.timing.bitrate
    report = scenario_load(scenario, bitrates=(bitrate,))
    load = report.loads[bitrate]
    warn = "  WARNING: above 70 %" if load > 0.7 else ""
    return (
        f"bus load at {bitrate // 1000} kbit/s (100 ms tick, worst-case stuffing): "
        f"{load * 100:.1f} % ({report.frames_per_s:.0f} frames/s){warn}"
    )


def wire_lines(report, scenario: Scenario) -> str:
    """The simulated bus of a run (a :class:`bus_sim.runners.simbus_lockstep.WireReport`):
    offered load per tick with exact stuffing, late frames, CAN errors and the controllers in
    trouble; a warning line when the bus was overloaded. On the wall clock (a
    :class:`bus_sim.runners.simbus_realtime.WallWireReport`): :func:`wall_wire_lines`."""
    from bus_sim.runners.simbus_realtime import WallWireReport

    if isinstance(report, WallWireReport):
        return wall_wire_lines(report)
    stats = report.stats
    slot_ms = report.cycle_s * 1e3
    lines = [
        f"simulated bus {stats.channel} at {stats.bitrate // 1000} kbit/s, {slot_ms:g} ms per "
        f"tick (exact stuffing): load mean {report.offered_mean:.1%}, worst "
        f"{report.offered_worst:.1%}; {stats.frames} frames, late {stats.late_frames} "
        f"(max {stats.max_lateness_s * 1e3:.3f} ms)",
        f"  CAN errors: error frames {stats.error_frames}, retransmissions "
        f"{stats.retransmissions}, collisions {stats.collisions}, frames dropped {stats.dropped}",
    ]
    if report.overwritten:
        lines.append(
            f"  {report.overwritten} unsent node frames replaced by the node's next ones "
            "(one transmit buffer per message)"
        )
    lines += _controller_lines(stats)
    if stats.overloaded or report.offered_worst > 1.0:
        lines.append(
            f"  WARNING: bus overloaded: {report.overloaded_ticks} of {len(report.offered)} ticks "
            f"did not carry their frames within {slot_ms:g} ms; {stats.late_frames} frames "
            "arrived late"
        )
    return "\n".join(lines)


def _controller_lines(stats) -> list[str]:
    """The (at most five) controllers in trouble of a channel, worst first, in one line."""
    troubled = [c for c in stats.controllers if c.tec or c.rec or c.bus_off_count]
    if not troubled:
        return []
    worst = sorted(troubled, key=lambda c: (-c.bus_off_count, -c.tec, c.name))
    shown = ", ".join(
        f"{c.name} {c.state.value} TEC {c.tec} REC {c.rec}"
        + (f" bus-off {c.bus_off_count}x" if c.bus_off_count else "")
        for c in worst[:5]
    )
    more = f" (+{len(worst) - 5} more)" if len(worst) > 5 else ""
    return [f"  controllers: {shown}{more}"]


def wall_wire_lines(report) -> str:
    """The simulated bus on the wall clock: load per second of wall time (mean, worst, the
    last), late frames, CAN errors, the controllers in trouble, the medium thread's cost; a
    warning line when frames had waited longer than a tick at the end of a second."""
    stats = report.stats
    windows = len(stats.slots)
    lines = [
        f"simulated bus {stats.channel} at {stats.bitrate // 1000} kbit/s on the wall clock, "
        f"{report.tick_s * 1e3:g} ms ticks: load per second mean {stats.load_mean:.1%}, worst "
        f"{stats.load_worst:.1%}, last {report.load_last:.1%} ({windows} s); {stats.frames} "
        f"frames, late {stats.late_frames} (max {stats.max_lateness_s * 1e3:.3f} ms)",
        f"  CAN errors: error frames {stats.error_frames}, retransmissions "
        f"{stats.retransmissions}, collisions {stats.collisions}, frames dropped {stats.dropped}",
    ]
    lines += _controller_lines(stats)
    driver = report.driver
    if driver is not None:
        lines.append(
            f"  medium thread: CPU {driver.cpu_s:.3f} s, {report.cpu_per_frame_s * 1e6:.1f} us "
            f"per frame; delivery after the EOF mean {driver.lag_mean_s * 1e3:.3f} ms, max "
            f"{driver.lag_max_s * 1e3:.3f} ms"
        )
    if report.overloaded_seconds or stats.late_frames:
        lines.append(
            f"  WARNING: bus overloaded: {report.overloaded_seconds} of {windows} seconds ended "
            f"with frames waiting longer than a tick; {stats.late_frames} frames arrived late"
        )
    return "\n".join(lines)


def guard_lines(result) -> list[str]:
    """What the simulator's own checks caught (a :class:`bus_sim.core.result.BusRunResult`):
    Sync frames it did not send, answers to stale Syncs it dropped, converter limits that acted
    and watchdog trips."""
    lines = []
    if result.foreign_syncs:
        lines.append(
            f"Sync frames not sent by the simulator: {result.foreign_syncs} (never taken as a "
            "tick; each a foreign_sync event in the log)"
        )
    stale = getattr(result, "stale_answers", 0)
    if stale:
        nodes = ", ".join(
            f"node {nid} {c['stale_answer']}"
            for nid, c in sorted(result.sim_node_drops.items())
            if c.get("stale_answer")
        )
        lines.append(
            f"answers to stale Syncs dropped: {stale} ({nodes}; frames a paused or stopped "
            "node computed before; never logged, each a stale_answer event in the log)"
        )
    plant, ticks = result.plant, result.plant_ticks
    if plant:
        names = {"rating": "rating clamp", "a2": "a2 cut-off", "a1": "a1 cut-off",
                 "no_root": "derated: above the pack's maximum power", "v_min": "derated at v_min",
                 "v_max": "derated at v_max", "i_max": "derated at i_max"}  # fmt: skip
        parts = [f"{names[k]} {plant[k]}x ({ticks[k]} BESS-ticks)" for k in names if plant.get(k)]
        if plant.get("watchdog"):
            parts.append(f"Cmd watchdog trips {plant['watchdog']} ({ticks['watchdog']} BESS-ticks)")
        lines.append("converter limits: " + ", ".join(parts) + " (events in the log)")
    if getattr(result, "network", None):  # [network]: the DC network's figures
        from bus_sim.cli.network_summary import network_lines

        lines += network_lines(result.network)
    if getattr(result, "soc_error", None):  # [sensors]: the nodes' own SoC estimates
        lines.append(soc_error_line(result.soc_error))
    return lines


def soc_error_line(err: dict) -> str:
    """The nodes' own SoC estimates against the true SoC (the paper's metrics above are taken
    against the true SoC): max |soc_measured - soc| over nodes and ticks, and at the end."""
    at = ""
    if err.get("max_t_h") is not None:
        at = f" at t = {err['max_t_h']:.3f} h"
    final = err.get("final") or {}
    last = ", ".join(f"{nid}: {e:+.2e}" for nid, e in sorted(final.items()))
    faults = ""
    if err.get("sensor_faults"):  # the sensor fault rows behind the error
        sf = err["sensor_faults"]
        faults = f"; sensor faults ({', '.join(sf['kinds'])}) on {sf['bess_ticks']} BESS-ticks"
    return (
        f"SoC estimate (soc_measured - soc, the nodes' own): max |e| {err['max_abs']:.2e}{at}; "
        f"final {last or 'n/a'}{faults}"
    )


def outcome_lines(outcome, per_node: bool = False) -> list[str]:
    """A run's metrics and verdict (a :class:`bus_sim.analysis.outcome.Outcome`): the table with the
    outcome's verdict, a table per part of a split graph, the coverage, the losses (scripted
    and detected, with their ticks) and the drops by reason per node, simulator side and node
    side; the same lines for ``run`` and ``sim``."""
    lines = []
    source = outcome.source
    if outcome.metrics is not None:
        lines.append(f"metrics from the log (max |xi| from {source}):")
        lines.append(
            metrics_table(outcome.metrics, outcome.trace, per_node, verdict=outcome.verdict())
        )
    else:
        lines.append("metrics from the log: none")
        lines.append(f"verdict: {outcome.verdict()}")
    from bus_sim.analysis.metrics import format_table

    for k, (nodes, m) in enumerate(outcome.components):
        lines.append(f"part {k + 1} of the split graph (nodes {', '.join(map(str, nodes))}):")
        lines.append(format_table([m]))
    lines.append(outcome.coverage_line())
    if outcome.reached_ticks is not None:
        lines.append(f"ticks: {outcome.reached_ticks} of {outcome.planned_ticks} planned")
    detected = [x for x in outcome.losses if not x.scripted]
    for loss in outcome.losses:
        if outcome.overload is None or loss.scripted:
            lines.append("loss: " + loss.text())
    if outcome.overload is not None and detected:
        from bus_sim.analysis.outcome import id_ranges

        back = sum(x.rejoin_tick is not None for x in detected)
        lines.append(
            f"losses while overloaded: {len(detected)} detected (not scripted) at nodes "
            f"{id_ranges(sorted({x.node for x in detected}))}, {back} rejoined"
        )
    rejected = rejected_line(outcome.sim_drops, "rejected by the simulator", per_node)
    if rejected:
        lines.append(rejected)
    if outcome.node_side_drops is None and outcome.node_side_source:
        lines.append(f"dropped by the nodes: {outcome.node_side_source}")
    elif outcome.node_side_drops and "Diag" in outcome.node_side_source:
        # nodes in other processes: what each reported in its last Diag (DroppedFrames)
        totals = {nid: sum(c.values()) for nid, c in outcome.node_side_drops.items()}
        if any(totals.values()):
            shown = ", ".join(f"node {nid}: {totals[nid]}" for nid in sorted(totals) if totals[nid])
            if not per_node and len(totals) > PER_NODE_MAX:
                shown = spread(totals, "d")
            lines.append(
                f"dropped by the nodes (their last Diag, DroppedFrames): "
                f"{sum(totals.values())}; {shown}"
            )
    return lines


def rejected_line(per_node_drops, label: str, per_node: bool = False) -> str | None:
    """``label: bad_crc 759; node 3: bad_crc 759``: totals by reason, then each node's (the
    nodes with most beyond :data:`PER_NODE_MAX` unless ``per_node``)."""
    per = {nid: c for nid, c in (per_node_drops or {}).items() if sum(c.values())}
    if not per:
        return None
    reasons: Counter = Counter()
    for c in per.values():
        reasons.update(c)
    order = sorted(per, key=lambda nid: (-sum(per[nid].values()), nid))
    shown = order if per_node or len(order) <= PER_NODE_MAX else order[:PER_NODE_MAX]
    parts = [
        f"node {nid}: " + ", ".join(f"{k} {v}" for k, v in sorted(per[nid].items()))
        for nid in sorted(shown)
    ]
    more = f"; {len(order) - len(shown)} more node(s)" if len(shown) < len(order) else ""
    return (
        f"{label}: "
        + ", ".join(f"{k} {v}" for k, v in sorted(reasons.items()))
        + "; "
        + "; ".join(parts)
        + more
    )
