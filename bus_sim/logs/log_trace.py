"""Read a run back from its MCAP log: the scenario and a :class:`Trace` of what crossed the bus.

Everything is computed from the raw frames on ``/can/...`` decoded with the DBC, not from the
simulator's ground-truth topic: the tick from ``Sync``, E_i and D_i from ``Meas``, Phat_i and
Ehat_i from ``Est``, P_i from ``Cmd``, the nodes' own max |xi| per channel, funnel violations
and dropped frames from ``Diag``. A node is live at tick k when its ``Cmd(k)`` is in the log.
The scenario is rebuilt from the texts the log embeds (the scenario and the files it uses:
:mod:`bus_sim.logs.logformat`), so a log is self-contained: it reads the same from any directory and
on another machine.

Event-triggered Est (``[communication] est = "event"``): Phat_i and Ehat_i come from the
nodes' own state logged on ``/node/state`` at every tick (:mod:`bus_sim.logs.log_state`), not from
the sparse Est frames; the frames sent per node and tick are in :attr:`Trace.est_sent`.

Funnel figures per edge: |xhat_i(t_k) - xhat_j(t_k)| / rho(t_k) from the two nodes' Est frames
of the tick (not sampled in a tick where either node sent no valid Est: a value held from an
earlier frame is not its estimate; an Est repeating the last alive counter is not valid),
raised, channel by channel, to the MaxXiPower / MaxXiSoc the nodes reported in their Diag
frames for that interval (the ticks since the previous Diag; a node's value is the worst over
its edges and its sub-steps, so this is conservative).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from bms_node.config import ESTIMATOR_KINDS, make_pair
from bus_sim.logs.log_state import read_node_state
from bus_sim.logs.logformat import scenario_from_log
from bus_sim.logs.runlog import EVENTS_TOPIC, STATE_TOPIC
from bus_sim.logs.trace import FunnelEscape, Trace
from bus_sim.mcaplog import McapReader
from dbc.codec import DropReason, get_codec
from dbc.errors import DecodeError, LogFileError, ScenarioError
from dbc.syncrule import SyncRule

if TYPE_CHECKING:
    from hil_scenarios.model import Scenario


@dataclass
class LoggedRun:
    scenario: Scenario
    trace: Trace
    truncated: bool = False
    problem: str | None = None
    frame_counts: Counter = field(default_factory=Counter)
    drops: Counter = field(default_factory=Counter)
    run_info: dict = field(default_factory=dict)
    frames: list | None = None  # the raw frames, when asked for
    #: the last Diag of each node: {node: {"FunnelViolations": n, "DroppedFrames": n, ...}}
    diagnostics: dict = field(default_factory=dict)
    #: damaged parts of the file that were skipped (bus_sim/mcaplog/salvage.py: Damage)
    damaged: list = field(default_factory=list)
    #: the ``/sim/events`` records (faults, losses, rejoins, ...), read in the same pass
    events: list = field(default_factory=list)
    #: frames the log's reader rejected, by the node their id names: {node: Counter(reason)}
    node_drops: dict = field(default_factory=dict)
    #: the last Sync tick in the log (None: no Sync); the run reached ``last_sync_tick + 1``
    #: of its ``scenario.timing.n_ticks + 1`` planned ticks
    last_sync_tick: int | None = None
    #: whether the nodes' Diag MaxXi values entered the funnel figures (see :func:`load_run`)
    diag_trusted: bool = True


_VALUES = ("soc", "load", "phat", "ehat", "power", "maxxi_p", "maxxi_e")
_FLAGS = ("alive", "fresh", "diag")


def _pack(row: dict, n: int) -> dict:
    """A complete tick's ``{(name, i): value}`` as arrays: name -> (values, present) for the
    values (None, SNA, is absent), name -> bool array for the flags. A tick of 127 nodes
    then holds a few kB instead of a thousand dictionary entries (10 h: 3,601 ticks)."""
    out: dict = {}
    for name in _VALUES:
        values, has = np.zeros(n), np.zeros(n, dtype=bool)
        for i in range(n):
            v = row.get((name, i))
            if v is not None:
                values[i], has[i] = v, True
        out[name] = (values, has)
    for name in _FLAGS:
        out[name] = np.array([(name, i) in row for i in range(n)], dtype=bool)
    return out


class _Gaps:
    """The damaged parts a log reader skipped (``damaged``: its growing list of
    :class:`bus_sim.mcaplog.salvage.Damage`), in log time: :meth:`crossed` is true once for
    the first frame after each."""

    def __init__(self, damaged: list | None) -> None:
        self.damaged = damaged
        self.seen = 0
        self.starts: list[float] = []

    def crossed(self, t_s: float) -> bool:
        damaged = self.damaged
        if damaged is None:
            return False
        if len(damaged) > self.seen:  # found while reading: the frames after it come next
            for d in damaged[self.seen :]:
                self.starts.append(-math.inf if d.start_ns is None else d.start_ns / 1e9)
            self.starts.sort(reverse=True)
            self.seen = len(damaged)
        if self.starts and t_s >= self.starts[-1]:
            while self.starts and t_s >= self.starts[-1]:
                self.starts.pop()
            return True
        return False


def diag_is_forgeable(scenario: Scenario) -> bool:
    """True when anyone on the bus can send a Diag the receivers accept: a secured run whose
    profile gives Diag no MAC (``classic``: docs/secoc.md). Security off is not a claim that
    frames are genuine; the fd profile authenticates Diag."""
    security = scenario.security
    return bool(security.on and security.profile == "classic")


def load_run(path: str, keep_frames: bool = False, trust_diag: bool | None = None) -> LoggedRun:
    """Read the MCAP log of ``bess-hil run`` at ``path``; see the module docstring.

    ``trust_diag``: whether the nodes' Diag MaxXi values raise the funnel figures; ``None``
    (default): unless :func:`diag_is_forgeable` (then the figures rest on the authenticated
    Est frames only, and :attr:`LoggedRun.diag_trusted` is False).
    """
    codec = get_codec()
    events: list = []
    states: list = []
    reader = McapReader(path, json_sink={EVENTS_TOPIC: events, STATE_TOPIC: states})
    meta = reader.metadata  # from the summary (or a pass over a cut file): frames stream
    frames = list(reader) if keep_frames or "scenario" not in meta else reader
    if "scenario" not in meta and reader.truncated:
        raise LogFileError(f"{path}: truncated ({reader.problem}) before its metadata records")
    if "scenario" not in meta:
        raise LogFileError(f"{path}: not a bess-hil run log (no 'scenario' metadata record)")
    try:
        scenario = scenario_from_log(path, meta, reader.attachments)
    except ScenarioError as exc:  # metadata carry no CRC: a damaged byte shows up here
        raise LogFileError(f"{path}: the scenario embedded in the log is not valid: {exc}") from exc
    run_info = dict(meta.get("run", {}))
    kind = run_info.get("estimator", scenario.estimator.kind)
    if kind not in ESTIMATOR_KINDS:  # metadata carry no CRC: a damaged byte shows up here
        raise LogFileError(
            f"{path}: metadata run.estimator = {kind!r} is no estimator "
            f"({', '.join(ESTIMATOR_KINDS)})"
        )
    if trust_diag is None:
        trust_diag = not diag_is_forgeable(scenario)

    ids = scenario.node_ids
    pos = {nid: i for i, nid in enumerate(ids)}
    n = len(ids)
    rows: dict[int, dict] = {}
    counts: Counter = Counter()
    drops: Counter = Counter()
    node_drops: dict[int, Counter] = {}
    last_sync: int | None = None
    tick = None
    est_counter: dict[int, int | None] = {}  # node position -> its last Est counter
    meas: dict = {}  # Meas values waiting for the Sync of their tick
    diagnostics: dict[int, dict] = {}
    period_ms = int(round(scenario.timing.period_s * 1000))
    sync_rule = SyncRule(period_ms)
    gaps = _Gaps(reader.damaged)
    for msg in frames:
        if gaps.crossed(msg.timestamp):
            # a damaged part of the file was skipped before this frame: the tick under way is
            # complete as it is, and the next Sync starts the sequence again
            if tick is not None and "alive" not in rows[tick]:
                rows[tick] = _pack(rows[tick], n)
            tick = None
            meas.clear()
            sync_rule.reset()
        try:
            d = codec.decode(msg)
        except DecodeError as exc:
            drops[exc.kind] += 1
            named = codec.parse_id(msg.arbitration_id) if not msg.is_extended_id else None
            if named is not None and named[1] is not None:
                node_drops.setdefault(named[1], Counter())[exc.kind] += 1
            continue
        if d.kind == "Sync":
            # the receivers' Sync acceptance rule (dbc/syncrule.py): a frame on the
            # Sync id that is repeated, behind, of another period or an unconfirmed jump is
            # not a tick; after a skipped damaged part of the log the next Sync starts again
            new = int(d.signals["Tick"])
            reason = sync_rule.judge(new, d.signals["PeriodMs"])
            if reason is not None:
                drops[reason] += 1
                continue
            counts[d.kind] += 1
            if sync_rule.restarted and tick is not None:
                # the first Sync's timeline was given up for another one two Syncs agreed on
                # (a forged first Sync): its tick is not one of the run's
                if tick in rows:
                    del rows[tick]
                last_sync = None
            last_sync = new if last_sync is None else max(last_sync, new)
            if tick is not None and new != tick and tick in rows:
                rows[tick] = _pack(rows[tick], n)  # complete: later frames go to the new tick
            tick = new
            rows.setdefault(tick, {}).update(meas)
            meas.clear()
            continue
        nid = d.node_id
        if nid is not None and nid not in pos:
            drops[DropReason.UNKNOWN_NODE.value] += 1  # as the simulator: not of this run
            continue
        assert nid is not None  # every kind but the Sync (above) is a node's
        counts[d.kind] += 1
        s = d.signals
        i = pos[nid]
        if d.kind == "Meas":
            # sent before the Sync of its tick: it belongs to the tick that Sync starts
            meas[("soc", i)], meas[("load", i)] = s["SoC"], s["Load"]
            continue
        if tick is None:
            continue
        row = rows.setdefault(tick, {})
        if d.kind == "Est":
            if est_counter.get(i) == d.counter:
                # the receivers' E2E rule: a repeated alive counter is not a new estimate
                # (a frozen counter, or a forged frame re-using the sender's counter)
                drops["repeated_counter"] += 1
                node_drops.setdefault(nid, Counter())["repeated_counter"] += 1
                continue
            est_counter[i] = d.counter
            row[("phat", i)], row[("ehat", i)] = s["PowerEstimate"], s["SocEstimate"]
            row[("fresh", i)] = True
        elif d.kind == "Cmd":
            row[("power", i)] = s["PowerSetpoint"]
            row[("alive", i)] = True
        elif d.kind == "Diag" and trust_diag:
            diagnostics[nid] = dict(s)
            # SNA (not available) counts as 0: the sampled values still cover the interval
            row[("diag", i)] = True
            row[("maxxi_p", i)] = s["MaxXiPower"] or 0.0
            row[("maxxi_e", i)] = s["MaxXiSoc"] or 0.0
    # the Meas/Sync of a tick precede its replies; a tick without replies (the log was cut
    # while it was under way) is dropped
    if tick is not None and "alive" not in rows[tick]:  # packed rows have string keys
        rows[tick] = _pack(rows[tick], n)
    ticks = sorted(k for k, row in rows.items() if row["alive"].any())
    if not ticks:
        raise NoCompleteTick(
            f"{path}: the log holds no complete tick (no Cmd of a node of the run)",
            scenario=scenario,
            events=events,
            node_drops=node_drops,
            drops=drops,
            frame_counts=counts,
            last_sync_tick=last_sync,
            truncated=reader.truncated,
        )
    K = len(ticks)
    arrays = {
        name: np.zeros((K, n))
        for name in ("soc", "load", "phat", "ehat", "power", "maxxi_p", "maxxi_e")
    }
    alive = np.zeros((K, n), dtype=bool)
    fresh = np.zeros((K, n), dtype=bool)  # a valid Est of the node in the tick
    diag = np.zeros((K, n), dtype=bool)  # a Diag of the node in the tick
    last = {name: np.zeros(n) for name in ("soc", "load", "phat", "ehat")}
    for r, k in enumerate(ticks):
        row = rows[k]
        for name in ("soc", "load", "phat", "ehat"):
            values, has = row[name]
            last[name] = np.where(has, values, last[name])
            arrays[name][r] = last[name]
        for name in ("power", "maxxi_p", "maxxi_e"):
            arrays[name][r] = row[name][0]  # absent or SNA: 0
        alive[r], fresh[r], diag[r] = row["alive"], row["fresh"], row["diag"]
    for name in ("soc", "load"):
        # a Meas the simulator did not send (frame_loss) holds the last one; before a node's
        # first Meas its value is unknown, not 0 (0 would read as "reached a2 at t = 0"): the
        # first logged value stands for the ticks before it
        first, got = np.zeros(n), np.zeros(n, dtype=bool)
        for k in ticks:
            values, has = rows[k][name]
            new = has & ~got
            first[new], got[new] = values[new], True
            if got.all():
                break
        cum = np.zeros(n, dtype=bool)
        for r, k in enumerate(ticks):
            cum |= rows[k][name][1]
            if cum.all():
                break
            arrays[name][r] = np.where(cum, arrays[name][r], first)
    if getattr(scenario, "sensors", None) is not None:
        _true_soc(path, ticks, arrays["soc"])
    est_sent = None
    state_missing = False
    if scenario.communication.event:
        # event-triggered Est: every node's estimate at every tick, as the node logged it;
        # a log without them (bess-hil sim: nodes started elsewhere) has them n/a
        try:
            est_sent = read_node_state(path, ticks, pos, arrays, fresh, records=states)
        except LogFileError:
            state_missing = True
    period_h = scenario.timing.period_h
    t = np.array(ticks, dtype=float) * period_h
    est_p, est_e = make_pair(scenario.estimator, kind)
    rho_p = np.array([est_p.funnel(x) for x in t])
    rho_e = np.array([est_e.funnel(x) for x in t])
    edges = [(a, b) for a, b in scenario.edges]
    m = len(edges)
    xi_p = np.zeros((K, m))
    xi_e = np.zeros((K, m))
    # a Diag's MaxXi covers the interval that ends at its tick
    # (the ticks after the previous Diag up to its own; not every later tick)
    cover = {"phat": np.zeros((K, n)), "ehat": np.zeros((K, n))}
    for name, key in (("phat", "maxxi_p"), ("ehat", "maxxi_e")):
        carry = np.zeros(n)
        for r in range(K - 1, -1, -1):
            beat = diag[r]
            carry[beat] = arrays[key][r, beat]
            cover[name][r] = carry
    violations: list[FunnelEscape] = []
    for e, (a, b) in enumerate(edges):
        ia, ib = pos[a], pos[b]
        on = alive[:, ia] & alive[:, ib]
        for arr, rho, name in ((xi_p, rho_p, "phat"), (xi_e, rho_e, "ehat")):
            sampled = np.abs(arrays[name][:, ia] - arrays[name][:, ib]) / rho
            # sampled only where both ends sent a valid Est in the tick: a held value of a
            # node whose frames the log could not read is not its estimate
            sampled = np.where(on & fresh[:, ia] & fresh[:, ib], sampled, 0.0)
            reported = np.maximum(cover[name][:, ia], cover[name][:, ib])
            arr[:, e] = np.where(on, np.maximum(sampled, reported), 0.0)
    for r in range(K):
        for channel, arr in (("power", xi_p), ("soc", xi_e)):
            for j in np.flatnonzero(arr[r] >= 1.0):
                violations.append(FunnelEscape(float(t[r]), channel, edges[j], float(arr[r, j])))
    trace = Trace(
        kind=kind,
        node_ids=list(ids),
        edges=edges,
        t=t,
        soc=arrays["soc"],
        power=arrays["power"],
        load=arrays["load"],
        phat=arrays["phat"],
        ehat=arrays["ehat"],
        alive=alive,
        rho_power=rho_p,
        rho_soc=rho_e,
        xi_power=xi_p,
        xi_soc=xi_e,
        violations=violations,
        mode="bus",
        est_sent=est_sent,
        state_missing=state_missing,
    )
    return LoggedRun(
        scenario=scenario,
        trace=trace,
        truncated=reader.truncated,
        problem=reader.problem,
        frame_counts=counts,
        drops=drops,
        run_info=run_info,
        frames=frames if keep_frames and isinstance(frames, list) else None,
        diagnostics=diagnostics,
        damaged=list(reader.damaged),
        events=events,
        node_drops=node_drops,
        last_sync_tick=last_sync,
        diag_trusted=trust_diag,
    )


class NoCompleteTick(LogFileError):
    """A log with no tick that any node answered (no Cmd of a node of the run): what the log
    did hold (the scenario, events, drops, the last Sync tick) rides along for the summary."""

    def __init__(self, message: str, **found) -> None:
        super().__init__(message)
        self.found = found


def _true_soc(path: str, ticks: list[int], soc: np.ndarray) -> None:
    """``[sensors]``: Meas carries no SoC (SNA; the nodes estimate theirs), so the paper's
    metrics take the true SoC from ``/sim/truth`` (the simulator's record of each tick)."""
    from bus_sim.mcaplog import iter_json

    row = {k: r for r, k in enumerate(ticks)}
    for _, _, rec in iter_json(path, "/sim/truth"):
        tick = rec.get("tick") if isinstance(rec, dict) else None
        r = row.get(tick) if isinstance(tick, int) else None
        if r is not None and len(rec.get("soc", ())) == soc.shape[1]:
            soc[r] = np.asarray(rec["soc"], dtype=float)
