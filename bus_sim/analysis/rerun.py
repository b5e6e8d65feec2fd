"""Re-run a recorded bus log through fresh nodes and compare their frames with the recorded ones.

``rerun_log(path)`` reads a ``bess-hil run`` MCAP log (:func:`bus_sim.logs.log_trace.load_run`),
builds one fresh :class:`bms_node.node.BmsNode` per BESS from the scenario in the log's
metadata (estimator kind from the ``run`` record) and feeds each node every recorded frame it
listens to (its Meas, the Sync, its neighbours' recorded Est frames, and anything injected on
those ids), in log order, without any bus. What a node emits is compared, data byte by data
byte and in order, with the frames that node sent in the same tick of the log.

How a log is cut into ticks: the lockstep clock (bus_sim/core/lockstep.py) logs each tick as the simulator's own frames
(injected frames, Meas, Sync; ``is_rx`` false) followed by the nodes' replies (``is_rx`` true,
sorted by arbitration id). A tick is one such run of own frames plus the replies after it; its
number is the Tick of its Sync. A node's expected frames in a tick are everything it emitted
while fed that tick's frames, in the canonical order (by arbitration id, the node's own order
kept); they are compared with the replies of that node in the tick.

The nodes' neighbours are the recorded ones, not the re-run ones: a difference shows up in the
node (and tick) where it arises, and does not cascade through the graph first.

Faults are reproduced as the run applied them: a ``node_loss`` node is fed nothing from the tick
it was stopped at; ``frame_loss`` receptions lost at a node are drawn with the same seeded
:class:`bus_sim.faults.kinds.RxLoss` the node agent used; the node-side faults (reboot, delay,
stuck_estimate, frozen_counter, bad_crc, corrupt, wrong_dlc) through a fresh
:class:`bus_sim.faults.kinds.NodeFaults` per node, as the nodes' fault layers (bus_sim/core/faultbus.py) applied them (babble and spoof
frames are in the log). A truncated log is compared up to its last complete tick.

The tick structure above is the lockstep clock's; a log of a real-time run (``run`` mode
``realtime``) has no such order, and the command line warns that a difference there may be one
of timing, not of the nodes.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from bms_node.node import BmsNode, NodeConfig
from bus_sim.faults.kinds import NodeFaults, RxLoss
from bus_sim.logs.log_trace import load_run
from bus_sim.progress import Progress
from dbc.codec import get_codec
from dbc.errors import BessHilError, DecodeError, LogFileError
from dbc.syncrule import SyncRule

#: The message kinds a node sends, compared by the re-run.
COMPARED_KINDS = ("Est", "Cmd", "Diag", "Heartbeat", "Soc")


@dataclass
class Difference:
    """The first frame where the re-run nodes and the log disagree."""

    tick: int | None
    time_s: float
    node: int
    position: int  # index of the frame among the node's frames of the tick
    recorded: can.Message | None  # None: the node now sends a frame the log does not hold
    now: can.Message | None  # None: the node no longer sends this recorded frame

    def describe(self) -> str:
        """Several lines: where, which message, the signal values recorded vs now."""
        codec = get_codec()
        ref = self.recorded if self.recorded is not None else self.now
        assert ref is not None  # a difference has a recorded frame, a frame now, or both
        parsed = codec.parse_id(ref.arbitration_id)
        message = parsed[0] if parsed else f"0x{ref.arbitration_id:03X}"
        tick = "?" if self.tick is None else str(self.tick)
        lines = [
            f"first difference: tick {tick}, t = {self.time_s:.3f} s ({self.time_s / 3600:.4f} h),"
            f" node {self.node}, {message} (frame {self.position + 1} of the node in the tick)",
            f"  recorded: {_frame_text(self.recorded)}",
            f"  now:      {_frame_text(self.now)}",
        ]
        return "\n".join(lines)


def _frame_text(msg: can.Message | None) -> str:
    if msg is None:
        return "(no frame)"
    head = f"0x{msg.arbitration_id:03X} [{msg.dlc}] {bytes(msg.data).hex(' ')}"
    try:
        d = get_codec().decode(msg)
    except DecodeError as exc:
        return f"{head}  (not decodable: {exc.kind})"
    values = ", ".join(f"{k}={_value(v)}" for k, v in d.signals.items())
    counter = "" if d.counter is None else f", counter={d.counter}"
    return f"{head}  {d.kind}: {values}{counter}"


def _value(v) -> str:
    if v is None:
        return "SNA"
    return f"{v:.6g}" if isinstance(v, float) else str(v)


@dataclass
class RerunResult:
    path: str
    ticks: int = 0  # ticks compared
    compared: Counter = field(default_factory=Counter)  # identical frames, by message kind
    difference: Difference | None = None
    truncated: bool = False
    problem: str | None = None
    kind: str = ""
    nodes: int = 0
    last_h: float = 0.0  # simulated time of the last tick compared equal
    mode: str = ""  # the run's mode from the log's ``run`` record

    @property
    def identical(self) -> bool:
        return self.difference is None

    def summary(self) -> str:
        total = sum(self.compared.values())
        kinds = ", ".join(
            f"{k} {self.compared[k]}" for k in COMPARED_KINDS if k != "Soc" or self.compared[k]
        )  # (Soc: a run with sensors only)
        verdict = "identical" if self.identical else "DIFFERENT"
        return (
            f"rerun {self.path}: {verdict}; {self.nodes} nodes ({self.kind}), {self.ticks} ticks,"
            f" {total} frames compared equal ({kinds})"
        )


@dataclass
class _Tick:
    own: list[can.Message] = field(default_factory=list)
    replies: list[can.Message] = field(default_factory=list)
    tick: int | None = None


def _ticks(frames: list[can.Message], period_ms: int) -> list[_Tick]:
    """Cut the log into ticks (see the module docstring); the Sync sequence rule of
    :func:`bus_sim.logs.log_trace.load_run` decides which Sync frame is the tick's."""
    codec = get_codec()
    sync_id = codec.frame_id("Sync")
    out: list[_Tick] = []
    cur: _Tick | None = None
    rule = SyncRule(period_ms)  # the receivers' Sync acceptance rule (dbc/syncrule.py)
    for msg in frames:
        if msg.is_rx:
            if cur is None:
                cur = _Tick()
                out.append(cur)
            cur.replies.append(msg)
            continue
        if cur is None or cur.replies:
            cur = _Tick()
            out.append(cur)
        cur.own.append(msg)
        if msg.arbitration_id == sync_id:
            try:
                sig = codec.decode(msg).signals
            except DecodeError:
                continue
            new = int(sig["Tick"])
            if rule.judge(new, sig["PeriodMs"]) is None and cur.tick is None:
                cur.tick = new
    return out


def rerun_log(
    path: str,
    progress: bool = False,
    node_factory: Callable[[NodeConfig], BmsNode] = BmsNode,
) -> RerunResult:
    """Re-run the log at ``path``; see the module docstring. Stops at the first difference.

    ``progress``: a progress line on stderr (simulated hours compared, frames/s).
    ``node_factory(config)`` builds each node (default :class:`BmsNode`).
    """
    try:
        run = load_run(path, keep_frames=True)
    except KeyError as exc:  # a metadata record without a field the scenario is rebuilt from
        raise LogFileError(
            f"{path}: {_missing_field(path, exc)}: cannot rebuild its scenario"
        ) from None
    except BessHilError:
        raise
    except ValueError as exc:  # metadata carry no CRC: e.g. an unknown run.estimator
        raise LogFileError(f"{path}: cannot read the log: {exc}") from None
    sc = run.scenario
    kind = run.run_info.get("estimator") or sc.estimator.kind
    codec = get_codec()
    result = RerunResult(
        path=str(path),
        truncated=run.truncated,
        problem=run.problem,
        kind=kind,
        nodes=sc.n,
        mode=run.run_info.get("mode", ""),
    )
    period_ms = int(round(sc.timing.period_s * 1000))
    dt_h = sc.timing.period_h
    ids = list(sc.node_ids)
    try:
        configs = {nid: NodeConfig.from_scenario(sc, nid, kind) for nid in ids}
    except ValueError as exc:  # metadata carry no CRC: ``run.estimator`` may be anything
        raise LogFileError(f"{path}: metadata run.estimator = {kind!r}: {exc}") from None
    nodes = {nid: node_factory(config) for nid, config in configs.items()}
    rx_filters = {}
    for nid in ids:
        loss = RxLoss(sc, nid)
        rx_filters[nid] = loss if loss else None
    node_faults = {}
    for nid in ids:
        faults = NodeFaults(sc, nid)
        node_faults[nid] = faults if faults else None
    dead_from = sc.loss_ticks  # node -> first tick lost (math.inf: never)
    sender: dict[int, tuple[str, int]] = {}
    for nid in ids:
        for k in COMPARED_KINDS:
            sender[codec.frame_id(k, nid)] = (k, nid)
    frames = run.frames or []
    if run.damaged:  # compared up to the first damaged part the reader skipped
        first = min(run.damaged, key=lambda d: d.start_ns if d.start_ns is not None else 0)
        t_cut = (first.start_ns or 0) / 1e9
        frames = [m for m in frames if m.timestamp < t_cut]
        result.truncated = True
        result.problem = f"damaged {first.describe()}"
    ticks = _ticks(frames, period_ms)
    if result.truncated and ticks:
        ticks = ticks[:-1]  # the last tick may have lost replies with the cut
    bar = Progress(sc.timing.duration_h, f"rerun {sc.name}") if progress else None
    try:
        _compare(ticks, ids, nodes, rx_filters, node_faults, dead_from, sender, dt_h, result, bar)
    finally:
        if bar is not None:
            bar.close(result.last_h, sum(result.compared.values()))
    return result


def _missing_field(path: str, exc: KeyError) -> str:
    """Which metadata record lacks the field ``exc`` names (``metadata record 'scenario' has no
    field 'text'``), as far as the log's metadata tell."""
    key = str(exc.args[0]) if exc.args else "?"
    try:
        from bus_sim.mcaplog.reader import McapFile

        mf = McapFile(path)
        try:
            metadata = mf.metadata
        finally:
            mf.close()
    except (OSError, LogFileError):
        metadata = {}
    if key in ("scenario", "run", "bess_hil.log") and key not in metadata:
        return f"no {key!r} metadata record"
    lacking = [name for name in ("scenario", "bess_hil.log", "run") if name in metadata
               and key not in metadata[name]]  # fmt: skip
    if lacking:
        return f"metadata record {lacking[0]!r} has no field {key!r}"
    return f"a metadata field {key!r} is missing"


def _compare(
    ticks, ids, nodes, rx_filters, node_faults, dead_from, sender, dt_h, result, bar
) -> None:
    live = list(ids)
    compared = 0
    for tk in ticks:
        if tk.tick is not None:
            live = [nid for nid in live if tk.tick < dead_from[nid]]
        emitted: dict[int, list[can.Message]] = {nid: [] for nid in ids}
        for msg in (*tk.own, *tk.replies):
            fid = msg.arbitration_id
            for nid in live:
                node = nodes[nid]
                if not node.wants(fid):
                    continue
                rx = rx_filters[nid]
                if rx is not None and not rx(msg, node):
                    continue
                faults = node_faults[nid]
                for frame in (msg,) if faults is None else faults.rx(msg, node):
                    out = node.on_frame(frame)
                    if out and faults is not None:
                        out = faults.tx(out, node)
                    if out:
                        emitted[nid].extend(out)
        recorded: dict[int, list[can.Message]] = {nid: [] for nid in ids}
        positions: dict[int, list[int]] = {nid: [] for nid in ids}
        for pos, msg in enumerate(tk.replies):
            who = sender.get(msg.arbitration_id)
            if who is not None:
                recorded[who[1]].append(msg)
                positions[who[1]].append(pos)
        first: tuple[int, Difference] | None = None
        for nid in ids:
            now = sorted(emitted[nid], key=lambda m: m.arbitration_id)  # stable
            # a node's frames in arbitration order (on one channel the log's order already;
            # with a plant channel its Cmd and Est travel on two wires at once)
            order = sorted(range(len(recorded[nid])), key=lambda i: recorded[nid][i].arbitration_id)
            recorded[nid] = [recorded[nid][i] for i in order]
            positions[nid] = [positions[nid][i] for i in order]
            rec = recorded[nid]
            for i in range(max(len(now), len(rec))):
                a = rec[i] if i < len(rec) else None
                b = now[i] if i < len(now) else None
                if a is not None and b is not None and _same(a, b):
                    continue
                where = positions[nid][i] if i < len(rec) else len(tk.replies)
                if first is None or where < first[0]:
                    t_s = a.timestamp if a is not None else _tick_time(tk, dt_h)
                    first = (where, Difference(tk.tick, t_s, nid, i, a, b))
                break
        if first is not None:
            result.difference = first[1]
            # frames of the tick before the difference still count as compared
            for nid in ids:
                for a, p in zip(recorded[nid], positions[nid]):
                    if p < first[0]:
                        result.compared[sender[a.arbitration_id][0]] += 1
            return
        for nid in ids:
            for a in recorded[nid]:
                result.compared[sender[a.arbitration_id][0]] += 1
                compared += 1
        result.ticks += 1
        if tk.tick is not None:
            result.last_h = tk.tick * dt_h
            if bar is not None:
                bar.update(result.last_h, compared)


def _same(a: can.Message, b: can.Message) -> bool:
    return (
        a.arbitration_id == b.arbitration_id
        and a.dlc == b.dlc
        and bytes(a.data) == bytes(b.data)
        and bool(a.is_extended_id) == bool(b.is_extended_id)
    )


def _tick_time(tk: _Tick, dt_h: float) -> float:
    if tk.tick is not None:
        return tk.tick * dt_h * 3600.0
    return tk.own[-1].timestamp if tk.own else 0.0


__all__ = ["COMPARED_KINDS", "Difference", "RerunResult", "rerun_log"]
