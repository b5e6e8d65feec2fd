"""One path from a run to its metrics and verdict: :func:`evaluate_log`, :func:`evaluate_trace`.

Every command that judges a run (``run``, ``sim``, ``simulate``, ``report``, ``sweep``, the
benchmarks) goes through here, so the same log gives the same figures everywhere. A log is read
once (:func:`bus_sim.logs.log_trace.load_run` collects ``/sim/events`` in the same pass).

The verdict cannot lie. Besides the paper's bounds (:attr:`bus_sim.analysis.metrics.Metrics.checks`),
the run itself is judged (each a *problem*, which makes the verdict "outside"):

- **coverage**: the metrics are taken over the nodes live at the end. A scenario node they do
  not cover is explained: a scripted ``node_loss`` is the paper's Case 3 ("over the remaining
  nodes") and is no problem; a node that never had a Cmd accepted, or one declared lost that the
  scenario did not script (at any tick, rejoined or not), is;
- **no live node** at the end: no figure can be taken;
- **a split graph**: the live nodes' communication graph fell apart; each part gets its own
  labelled figures and the whole fails;
- **incomplete**: the run ended before its last planned tick (``timing.n_ticks``), or could not
  complete: exit code 3, whatever ``--check`` says;
- **overloaded** (real time, judged from the run's own report, which the runners also log as
  a ``realtime_overload`` event, so a log read alone is judged alike): a node missed deadlines
  (its answer went out after the next Sync was due, or its timer skipped ticks) or the
  simulator fired late, above :data:`bus_sim.core.realtime.OVERLOAD_SHARE`. One entry names
  the deadline misses per node (:func:`overload_text`); the node losses the simulator detected
  meanwhile follow from it and are not listed again as problems of their own.

When security is on, no figure rests on a frame a forger could send: the funnel figures come
from the nodes' own state when the nodes ran in this process (``node_max_xi`` of the run's
result), otherwise from the authenticated Est frames (a Diag carries no MAC in the ``classic``
profile, so its MaxXi and DroppedFrames are not used); :attr:`Outcome.source` names it.

Exit codes (README "Exit codes"): 0 completed, 1 outside the bounds with ``--check``, 2 bad
input, 3 the run could not complete or ended before its last planned tick, 130 interrupted.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from bus_sim.analysis.metrics import Metrics, compute, subtrace
from bus_sim.core.realtime import OVERLOAD_EVENT
from hil_scenarios.faults import with_node_losses
from hil_scenarios.model import FaultSpec

if TYPE_CHECKING:
    from bus_sim.logs.log_trace import LoggedRun
    from bus_sim.logs.trace import Trace
    from hil_scenarios.model import Scenario

EXIT_OK = 0
EXIT_OUTSIDE = 1
EXIT_BAD_INPUT = 2
EXIT_INCOMPLETE = 3
EXIT_INTERRUPTED = 130

#: The exit-code table, as the README and ``--help`` give it.
EXIT_CODES = {
    EXIT_OK: "the run completed (with --check: and every computed metric is within its bound)",
    EXIT_OUTSIDE: "--check: a metric outside its bound, or the run judged outside (no live "
    "node, no Cmd, an unscripted loss, a split graph); sim --check --dut N: a DUT failed a "
    "check; rerun: the logs differ",
    EXIT_BAD_INPUT: "bad input (a scenario field, an option, a file, a missing package)",
    EXIT_INCOMPLETE: "the run could not complete or ended before its last planned tick",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C, SIGTERM)",
}


@dataclass
class Loss:
    """A node out of the run: scripted (a ``node_loss`` fault) or detected (silence)."""

    node: int
    scripted: bool
    tick: int  # first tick it was out (detected: the tick after it was last heard)
    t_h: float
    detected_tick: int | None = None  # the tick at whose end the silence was declared
    rejoin_tick: int | None = None  # its boot-up after the loss (None: not back)

    def text(self) -> str:
        if self.scripted:
            return (
                f"node {self.node}: scripted node_loss at t = {self.t_h:.4f} h (tick {self.tick})"
            )
        back = (
            f", rejoined at tick {self.rejoin_tick}"
            if self.rejoin_tick is not None
            else ", not back"
        )
        return (
            f"node {self.node}: lost (not scripted) from tick {self.tick} (t = {self.t_h:.4f} h"
            f"; declared at tick {self.detected_tick}){back}"
        )


@dataclass
class Outcome:
    """A run's metrics and verdict, and what they rest on."""

    name: str
    node_ids: list[int]
    planned_ticks: int
    reached_ticks: int | None  # ticks the run carried (None: unknown, e.g. a reference trace)
    metrics: Metrics | None  # over the covered nodes; None when none could be taken
    components: list[tuple[list[int], Metrics]] = field(default_factory=list)  # a split graph
    covered: list[int] = field(default_factory=list)
    excluded: dict[int, str] = field(default_factory=dict)  # node -> why not covered
    losses: list[Loss] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)  # each makes the verdict "outside"
    node_problems: list[tuple[int, str]] = field(default_factory=list)  # (node, what), ditto
    incomplete: str | None = None  # why the run did not complete (exit 3)
    interrupted: bool = False
    source: str = "Est and Diag frames"  # where the funnel figures come from
    sim_drops: dict[int, Counter] = field(default_factory=dict)  # the simulator's, per node
    node_side_drops: dict[int, Counter] | None = None  # the nodes' checkers (None: n/a)
    node_side_source: str = ""
    trace: Trace | None = None
    logged: LoggedRun | None = None  # when read from a log
    #: the scenario the metrics were taken against: detected losses added as node_loss
    #: faults (:func:`hil_scenarios.faults.with_node_losses`)
    judged_scenario: Scenario | None = None
    #: real time, overloaded: deadline misses per node (the nodes' own counts), else None
    overload: dict[int, int] | None = None
    overload_sim_late: int = 0  # the simulator's late firings, with ``overload``

    # ---------------------------------------------------------------- the verdict
    @property
    def failed(self) -> list[str]:
        """What makes the verdict "outside": metric checks that failed, then the problems."""
        from bus_sim.analysis.metrics import SHORT_NAMES

        out = []
        if self.metrics is not None:
            out += [
                SHORT_NAMES.get(name, name)
                for name, ok in self.metrics.within_bounds.items()
                if not ok and name not in ("a live node", "live graph connected")
            ]
        for k, (_, part) in enumerate(self.components):
            out += [
                f"{SHORT_NAMES.get(name, name)} (part {k + 1})"
                for name, ok in part.within_bounds.items()
                if not ok
            ]
        return (
            out
            + grouped_by_reason(self.node_problems)
            + self.problems
            + ([self.incomplete] if self.incomplete else [])
        )

    @property
    def ok(self) -> bool:
        return not self.failed

    @property
    def not_applicable(self) -> list[str]:
        from bus_sim.analysis.metrics import SHORT_NAMES

        if self.metrics is None:
            return []
        return [SHORT_NAMES.get(n, n) for n in self.metrics.not_applicable]

    def verdict(self) -> str:
        if self.failed:
            text = "outside: " + ", ".join(self.failed)
        else:
            text = "all within paper bounds"
        if self.not_applicable and not self.components:
            text += f" (n/a for this run: {', '.join(self.not_applicable)})"
        return text

    def exit_code(self, check: bool) -> int:
        """The documented exit code (module docstring) of a run with this outcome."""
        if self.interrupted:
            return EXIT_INTERRUPTED
        if self.incomplete:
            return EXIT_INCOMPLETE
        if check and not self.ok:
            return EXIT_OUTSIDE
        return EXIT_OK

    def coverage_line(self) -> str:
        """How many of the scenario's nodes the metrics cover, and why not the others."""
        n, k = len(self.node_ids), len(self.covered)
        if not self.excluded:
            return f"metrics over all {n} nodes"
        why = "; ".join(grouped_by_reason(sorted(self.excluded.items())))
        scripted_only = all(
            "scripted" in t and "not scripted" not in t for t in self.excluded.values()
        )
        over = " (over the remaining nodes)" if scripted_only and k else ""
        return f"metrics over {k} of {n} nodes{over}: {why}"

    # ---------------------------------------------------------------- machine-readable
    def as_json(self, check: bool = False) -> dict:
        """The result as JSON-ready values (NaN and inf become null): ``--summary-json``."""

        def clean(x):
            if isinstance(x, float):
                return x if math.isfinite(x) else None
            if isinstance(x, dict):
                return {str(k): clean(v) for k, v in x.items()}
            if isinstance(x, (list, tuple)):
                return [clean(v) for v in x]
            if isinstance(x, Counter):
                return dict(x)
            return x

        def metrics_json(m: Metrics | None) -> dict | None:
            if m is None:
                return None
            d = m.as_dict()
            d["checks"] = m.checks
            return d

        return clean(
            {
                "format": "bess_hil.summary/1",
                "scenario": self.name,
                "nodes": self.node_ids,
                "ticks": {"planned": self.planned_ticks, "reached": self.reached_ticks},
                "coverage": {
                    "covered": self.covered,
                    "excluded": {str(k): v for k, v in self.excluded.items()},
                    "text": self.coverage_line(),
                },
                "losses": [dataclasses.asdict(x) for x in self.losses],
                "metrics": metrics_json(self.metrics),
                "components": [
                    {"nodes": nodes, "metrics": metrics_json(m)} for nodes, m in self.components
                ],
                "source": self.source,
                "sim_drops": {str(k): dict(v) for k, v in self.sim_drops.items()},
                "node_side_drops": None
                if self.node_side_drops is None
                else {str(k): dict(v) for k, v in self.node_side_drops.items()},
                "problems": self.problems,
                "overload": None
                if self.overload is None
                else {
                    "deadline_misses": {str(k): v for k, v in self.overload.items()},
                    "sim_late": self.overload_sim_late,
                },
                "node_problems": [{"node": nid, "what": what} for nid, what in self.node_problems],
                "incomplete": self.incomplete,
                "interrupted": self.interrupted,
                "verdict": self.verdict(),
                "failed": self.failed,
                "ok": self.ok,
                "exit_code": self.exit_code(check),
                "check": check,
            }
        )


#: Up to this many nodes a reason is named per node; beyond, the nodes are grouped by reason.
NAMED_NODES_MAX = 8


def id_ranges(ids: list[int]) -> str:
    """``[1, 2, 3, 5, 7, 8]`` -> ``1-3, 5, 7-8``."""
    out: list[str] = []
    run: list[int] = []
    for nid in sorted(ids):
        if run and nid == run[-1] + 1:
            run.append(nid)
            continue
        if run:
            out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
        run = [nid]
    if run:
        out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
    return ", ".join(out)


def grouped_by_reason(items: list[tuple[int, str]]) -> list[str]:
    """``node 3: no Cmd accepted`` per node, or beyond :data:`NAMED_NODES_MAX` nodes one entry
    per reason: ``no Cmd accepted: 41 nodes (87-127)``."""
    if len(items) <= NAMED_NODES_MAX:
        return [f"node {nid}: {what}" for nid, what in items]
    by: dict[str, list[int]] = {}
    for nid, what in items:
        by.setdefault(what, []).append(nid)
    return [
        f"{what}: {len(ids)} node{'s' if len(ids) != 1 else ''} ({id_ranges(ids)})"
        for what, ids in by.items()
    ]


def overload_text(misses: dict[int, int], sim_late: int) -> str:
    """The verdict entry of an overloaded real-time run: deadline misses per node (up to
    :data:`NAMED_NODES_MAX` nodes by name, beyond that the total and the worst node) and the
    simulator's late firings."""
    if len(misses) <= NAMED_NODES_MAX:
        per = ", ".join(f"{nid}: {n}" for nid, n in sorted(misses.items())) or "n/a"
        text = f"overloaded (deadline misses per node {per}"
    else:
        worst = max(sorted(misses), key=lambda nid: misses[nid])
        missed = sorted(nid for nid, n in misses.items() if n)
        text = (
            f"overloaded ({sum(misses.values())} deadline misses at {len(missed)} of "
            f"{len(misses)} nodes ({id_ranges(missed)}), most {misses[worst]} at node {worst}"
        )
    return text + (f"; simulator {sim_late} firings late)" if sim_late else ")")


def logged_overload(events: list) -> tuple[dict[int, int], int] | None:
    """The deadline misses per node and the simulator's late firings of the run's
    :data:`OVERLOAD_EVENT`, or None (not overloaded, or a log of a version without it)."""
    for rec in events:
        if rec.get("kind") == OVERLOAD_EVENT:  # bus_sim.core.realtime
            detail = rec.get("detail") or {}
            misses = {int(k): int(v) for k, v in (detail.get("deadline_misses") or {}).items()}
            return misses, int(detail.get("sim_late", 0))
    return None


def _judge_overload(out: Outcome, report, events: list) -> None:
    """Real time: an overloaded run (:meth:`bus_sim.core.realtime.RealtimeReport.overload`,
    or its :data:`OVERLOAD_EVENT` in the log) gets one verdict entry; the unscripted losses
    detected meanwhile are its consequence."""
    if report is not None:
        misses = report.overload()
        sim_late = int(report.sim_late)
    else:
        found = logged_overload(events)
        misses, sim_late = found if found is not None else (None, 0)
    if misses is None:
        return
    out.overload = misses
    out.overload_sim_late = sim_late
    out.node_problems = [
        (nid, what) for nid, what in out.node_problems if not what.startswith("lost (not scripted)")
    ]
    out.problems.insert(0, overload_text(misses, out.overload_sim_late))


# -------------------------------------------------------------------- building it
def _scripted_losses(scenario) -> dict[int, FaultSpec]:
    """Node -> the spec of its first ``node_loss`` fault (in table order)."""
    out: dict[int, FaultSpec] = {}
    for spec in scenario.fault_specs:
        if spec.kind == "node_loss" and spec.node is not None:
            out.setdefault(int(spec.node), spec)
    return out


def _losses(scenario, events) -> list[Loss]:
    """Scripted and detected losses from the scenario and the log's events, in time order."""
    dt_h = scenario.timing.period_h
    scripted = _scripted_losses(scenario)
    out = [
        Loss(node=nid, scripted=True, tick=spec.k0, t_h=float(spec.t_start_h))
        for nid, spec in scripted.items()
        if spec.t_start_h <= scenario.timing.duration_h
    ]
    detected: list[Loss] = []
    for rec in sorted(events, key=lambda r: float(r.get("t_h", 0.0))):
        kind, nid = rec.get("kind"), rec.get("node")
        if nid is None:
            continue
        nid = int(nid)
        if kind == "heartbeat_loss":
            if nid in scripted:
                continue
            detail = rec.get("detail", {}) or {}
            last = detail.get("last_heard_tick")
            first = 0 if last is None else int(last) + 1
            detected.append(
                Loss(
                    node=nid,
                    scripted=False,
                    tick=first,
                    t_h=first * dt_h,
                    detected_tick=int(round(float(rec["t_h"]) / dt_h)),
                )
            )
        elif kind in ("boot_up", "node_rejoin"):
            for loss in detected:
                if loss.node == nid and loss.rejoin_tick is None:
                    loss.rejoin_tick = int(round(float(rec["t_h"]) / dt_h))
    return sorted(out + detected, key=lambda x: (x.tick, x.node))


def _judge(
    trace,
    scenario,
    *,
    losses: list[Loss],
    reached_ticks: int | None,
    interrupted: bool = False,
    node_max_xi: dict | None = None,
    diag_trusted: bool = True,
    incomplete: str | None = None,
    every_tick: bool = False,
) -> Outcome:
    """Metrics, coverage and problems of ``trace`` (the shared core of both entry points)."""
    # each detected loss a node_loss from when the node fell silent: the metrics' settled
    # window then leaves out its re-convergence, as for a scripted (Case 3) loss
    judged = with_node_losses(scenario, [(x.node, x.t_h) for x in losses if not x.scripted])
    planned = scenario.timing.n_ticks + 1
    out = Outcome(
        name=scenario.name,
        node_ids=list(scenario.node_ids),
        planned_ticks=planned,
        reached_ticks=reached_ticks,
        metrics=None,
        losses=losses,
        interrupted=interrupted,
        trace=trace,
        incomplete=incomplete,
        judged_scenario=judged,
    )
    if reached_ticks is not None and reached_ticks < planned and incomplete is None:
        out.incomplete = (
            f"ended at tick {reached_ticks - 1} of {planned - 1} planned "
            f"(t = {(reached_ticks - 1) * scenario.timing.period_h:.4g} of "
            f"{scenario.timing.duration_h:g} h)"
        )
    if trace is None:
        out.problems.append("no Cmd arrived: no tick was answered")
        for nid in out.node_ids:
            out.excluded[nid] = "no Cmd accepted"
        return out
    m = compute(trace, judged)
    if trace.state_missing:
        out.source = (
            "n/a for the estimates: an event-triggered run whose nodes reported no state "
            "(/node/state; nodes started elsewhere report none), so only their sparse Est "
            "frames are known"
        )
    elif node_max_xi:  # the nodes' own state: a source no forged frame reaches
        own_p = max((v[0] for v in node_max_xi.values()), default=0.0)
        own_e = max((v[1] for v in node_max_xi.values()), default=0.0)
        m.max_xi_power = max(own_p, m.max_xi_power)
        m.max_xi_soc = max(own_e, m.max_xi_soc)
        if m.has_funnel:
            m.funnel_held = bool(max(m.max_xi_power, m.max_xi_soc) < 1.0)
        out.source = "the nodes' own state (as the nodes hold or report it) and the Est frames"
    elif not diag_trusted:
        out.source = (
            "authenticated Est frames, sampled at the ticks (a Diag carries no MAC in the "
            "classic profile: its MaxXi is not used)"
        )
    out.metrics = m
    alive_end = trace.alive[-1]
    ever = trace.alive.any(axis=0)
    out.covered = [nid for nid, a in zip(trace.node_ids, alive_end) if a]
    by_node = {x.node: x for x in losses}
    for i, nid in enumerate(trace.node_ids):
        loss = by_node.get(nid)
        if loss is not None and not loss.scripted:
            out.node_problems.append((nid, f"lost (not scripted) at tick {loss.tick}"))
        if alive_end[i]:
            continue
        if loss is not None and loss.scripted:
            out.excluded[nid] = f"scripted node_loss at t = {loss.t_h:.4g} h"
        elif loss is not None:
            out.excluded[nid] = f"lost from tick {loss.tick}, not scripted"
        elif not ever[i]:
            out.excluded[nid] = "no Cmd accepted"
            out.node_problems.append((nid, "no Cmd accepted"))
        else:
            last = int(round(float(trace.t[_last_alive(trace, i)]) / scenario.timing.period_h))
            out.excluded[nid] = f"no Cmd after tick {last}"
            out.node_problems.append((nid, f"no Cmd after tick {last}"))
    if every_tick and reached_ticks is not None:
        _missed_cmds(out, trace, scenario, losses, reached_ticks)
    parts = m.components or []
    if not parts:
        out.problems.append("no live node at the end")
    elif len(parts) > 1:
        out.problems.append(
            "live graph split into " + " | ".join(",".join(map(str, p)) for p in parts)
        )
        for part in parts:
            sub = compute(subtrace(trace, part), judged)
            out.components.append((part, sub))
    return out


def _missed_cmds(out: Outcome, trace, scenario, losses: list[Loss], reached: int) -> None:
    """Lockstep: every live node answers every tick. A node of the metrics whose Cmd is missing
    from ticks it owed (before a scripted loss, outside a detected loss and its rejoin) is a
    problem: the plant held a stale set-point there (late, rejected or never sent)."""
    import numpy as np

    period_h = scenario.timing.period_h
    rows = np.rint(trace.t / period_h).astype(int)
    for i, nid in enumerate(trace.node_ids):
        if nid in out.excluded:
            continue  # explained already (lost, never answered, silent at the end)
        owed = np.ones(reached, dtype=bool)
        for loss in losses:
            if loss.node != nid:
                continue
            end = reached if loss.rejoin_tick is None or loss.scripted else loss.rejoin_tick + 1
            owed[loss.tick : end] = False
        answered = np.zeros(reached, dtype=bool)
        hit = rows[trace.alive[:, i]]
        answered[hit[(hit >= 0) & (hit < reached)]] = True
        missed = np.flatnonzero(owed & ~answered)
        if missed.size:
            out.node_problems.append(
                (
                    nid,
                    f"no Cmd in {missed.size} of {int(owed.sum())} ticks (first tick {missed[0]})",
                )
            )


def _last_alive(trace, col: int) -> int:
    """Row of the last tick at which column ``col`` was live."""
    rows = trace.alive[:, col].nonzero()[0]
    return int(rows[-1]) if rows.size else 0


def drop_partial_ticks(trace):
    """Cut the last ticks of a cut-short log where fewer nodes answered than the tick before.

    A killed run stops in the middle of a tick: some nodes' frames of that tick are in the log,
    others not, which would read as nodes dying at the very end.
    """
    from bus_sim.logs.trace import clip_trace

    live = trace.alive.sum(axis=1)
    k = live.size - 1
    while k > 1 and live[k] < live[k - 1]:
        k -= 1
    return trace if k == live.size - 1 else clip_trace(trace, float(trace.t[k]))


def extend_to_tick(trace, last_tick: int | None, period_h: float):
    """``trace`` with rows for the ticks after its last one up to ``last_tick`` (ticks the
    simulator ran but no node answered): every node not live there, values held, no xi. So a
    run whose nodes all fell silent ends with no live node instead of at its last answer."""
    if last_tick is None or trace.t.size == 0:
        return trace
    last_row = int(round(float(trace.t[-1]) / period_h))
    extra = last_tick - last_row
    if extra <= 0:
        return trace
    import numpy as np

    t_more = (np.arange(last_row + 1, last_tick + 1, dtype=float)) * period_h

    def held(a):
        return np.vstack([a, np.repeat(a[-1:], extra, axis=0)])

    def zeros(a):
        return np.vstack([a, np.zeros((extra,) + a.shape[1:], dtype=a.dtype)])

    changes = {
        "t": np.concatenate([trace.t, t_more]),
        "soc": held(trace.soc),
        "load": held(trace.load),
        "phat": held(trace.phat),
        "ehat": held(trace.ehat),
        "power": zeros(trace.power),
        "alive": zeros(trace.alive),
        "xi_power": zeros(trace.xi_power),
        "xi_soc": zeros(trace.xi_soc),
    }
    rho = []
    for name in ("rho_power", "rho_soc"):
        arr = getattr(trace, name)
        rho.append(np.concatenate([arr, np.repeat(arr[-1:], extra)]))
    changes["rho_power"], changes["rho_soc"] = rho  # held: no xi is taken there
    if trace.est_sent is not None:
        changes["est_sent"] = zeros(trace.est_sent)
    if trace.bus_offered is not None:
        changes["bus_offered"] = np.concatenate([trace.bus_offered, np.zeros(extra)])
    return dataclasses.replace(trace, **changes)


def evaluate_trace(
    trace, scenario, *, reached_ticks: int | None = None, events: list | None = None
) -> Outcome:
    """The outcome of a trace made in memory (the reference runner): its scenario's scripted
    losses and, from ``events`` (``/sim/events`` records), detected losses and rejoins."""
    return _judge(
        trace, scenario, losses=_losses(scenario, events or []), reached_ticks=reached_ticks
    )


def evaluate_log(path: str, run=None, *, trust_diag: bool | None = None) -> Outcome:
    """The outcome of the run logged at ``path`` (read once); ``run``: its
    :class:`bus_sim.runners.result.RunResult` when the run happened in this process (what only
    the run knows: interruption, the simulator's drops per node, the nodes' own state)."""
    from bus_sim.logs.log_trace import NoCompleteTick, load_run

    result = getattr(run, "result", None)
    try:
        logged = load_run(path, trust_diag=trust_diag)
    except NoCompleteTick as exc:
        found = exc.found
        scenario = found["scenario"]
        last = found["last_sync_tick"]
        out = _judge(
            None,
            scenario,
            losses=_losses(scenario, found["events"]),
            reached_ticks=None if last is None else last + 1,
            interrupted=bool(getattr(result, "interrupted", False)),
        )
        out.sim_drops = dict(getattr(result, "sim_node_drops", None) or found["node_drops"])
        out.node_side_source = "n/a (no tick was answered)"
        return out
    scenario = logged.scenario
    trace = logged.trace
    if logged.truncated:
        trace = drop_partial_ticks(trace)
    else:
        trace = extend_to_tick(trace, logged.last_sync_tick, scenario.timing.period_h)
    logged.trace = trace
    realtime = "realtime" in str(logged.run_info.get("mode", ""))
    if realtime:
        from bus_sim.analysis.realtime_metrics import fill_missed

        trace = fill_missed(trace, logged.events)
        logged.trace = trace
    node_max_xi = None
    secured = getattr(scenario, "security", None) is not None and scenario.security.on
    if secured and result is not None:
        node_max_xi = getattr(result, "node_max_xi", None)
    last = logged.last_sync_tick
    reached = None if last is None else last + 1
    if logged.truncated and not getattr(result, "interrupted", False):
        incomplete = f"the log is cut short ({logged.problem})" if logged.problem else None
    else:
        incomplete = None
    out = _judge(
        trace,
        scenario,
        losses=_losses(scenario, logged.events),
        reached_ticks=reached,
        interrupted=bool(getattr(result, "interrupted", False)),
        node_max_xi=node_max_xi,
        diag_trusted=logged.diag_trusted,
        incomplete=incomplete,
        every_tick=not realtime,  # lockstep: every live node answers every tick
    )
    out.logged = logged
    if realtime:
        _judge_overload(out, getattr(run, "realtime", None), logged.events)
    sim = getattr(result, "sim_node_drops", None)
    out.sim_drops = dict(sim) if sim is not None else dict(logged.node_drops)
    if result is not None and getattr(result, "node_drops", None):
        out.node_side_drops = {k: Counter(v) for k, v in result.node_drops.items()}
        out.node_side_source = (
            "the node processes' reports at exit"
            if getattr(run, "processes", False)
            else "the nodes' checkers (in this process)"
        )
    elif logged.diag_trusted:
        out.node_side_drops = {
            nid: Counter({"reported": int(d.get("DroppedFrames") or 0)})
            for nid, d in logged.diagnostics.items()
        }
        out.node_side_source = "the nodes' last Diag (DroppedFrames)"
    else:
        out.node_side_drops = None
        out.node_side_source = "n/a (Diag carries no MAC in the classic profile)"
    return out
