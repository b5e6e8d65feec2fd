"""Lockstep with ideal delivery: the plant and the nodes in one thread, no bus, no log.

Each frame is handed only to the nodes that listen to it, without copies: what is left is the
nodes' own work (E2E checks, estimator integration, allocation, encoding). Used to compare the
ways of running nodes (separate :class:`bms_node.node.BmsNode` objects, one
:class:`bms_node.group.NodeGroup`) frame for frame (tests/test_group.py) and to time their
per-tick cost (bench/bench_kernel.py).

Per tick k the frames are those of the tick engine (:mod:`bus_sim.core.engine`): Meas(k) of
every live node and Sync(k) (:func:`bus_sim.core.engine.plant_frames`), then the nodes' answers in
arbitration order (Est, Heartbeat, Cmd), which are delivered to their listeners; the Cmd
set-points drive the plant over [t_k, t_k+1]. Faults: only ``node_loss`` (a lost node is fed
nothing from its loss on and supplies no power).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np

from bms_node.group import NodeGroup
from bms_node.node import BmsNode, NodeConfig
from bus_sim.core.engine import plant_frames
from bus_sim.plant.loads import LoadSet
from bus_sim.plant.soc import PlantParams, step_held
from dbc.codec import get_codec

#: How the nodes are run: one BmsNode object per node, or one NodeGroup.
STYLES = ("single", "group")


class _Singles:
    """Separate BmsNodes behind the group's delivery interface (ideal routing by id)."""

    def __init__(self, scenario, kind: str | None) -> None:
        self.nodes = {
            nid: BmsNode(NodeConfig.from_scenario(scenario, nid, kind)) for nid in scenario.node_ids
        }
        routes: dict[int, list[BmsNode]] = {}
        for node in self.nodes.values():
            for fid in sorted(node.frame_ids):
                routes.setdefault(fid, []).append(node)
        self._routes = routes

    def deliver(self, msg: can.Message, to=None) -> dict[int, list[can.Message]]:
        out = {}
        for node in self._routes.get(msg.arbitration_id, ()):
            if to is not None and node.node_id not in to:
                continue
            answers = node.on_frame(msg)
            if answers:
                out[node.node_id] = answers
        return out


@dataclass
class IdealRun:
    """What :func:`run_ideal` measured and, if asked, recorded."""

    ticks: int
    node_s: float  # wall time spent handing frames to the nodes (their whole work)
    tick_s: list[float] = field(default_factory=list)  # the same per tick
    tick_cpu_s: list[float] = field(default_factory=list)  # CPU time of this thread per tick
    frames: list[tuple[int, bytes]] = field(default_factory=list)  # every node answer, in order
    nodes: dict = field(default_factory=dict)  # node id -> BmsNode (final state)

    @property
    def node_ms_per_tick(self) -> float:
        return 1e3 * self.node_s / max(self.ticks, 1)

    @property
    def node_ms_median(self) -> float:
        """Median per-tick wall time."""
        return 1e3 * float(np.median(self.tick_s)) if self.tick_s else 0.0

    @property
    def node_cpu_ms_median(self) -> float:
        """Median per-tick CPU time of the thread (less sensitive to other load on the
        machine than wall time)."""
        return 1e3 * float(np.median(self.tick_cpu_s)) if self.tick_cpu_s else 0.0


def run_ideal(
    scenario,
    style: str = "group",
    kind: str | None = None,
    ticks: int | None = None,
    record: bool = False,
    on_tick: Callable[[int, dict[int, list[can.Message]]], None] | None = None,
) -> IdealRun:
    """Run ``scenario`` for ``ticks`` ticks (default: all) with nodes of ``style``.

    ``record``: keep every answer frame as (id, data bytes), in order. ``on_tick(k, answers)``
    is called with each tick's answers per node.
    """
    if style not in STYLES:
        raise ValueError(f"style must be one of {STYLES}, not {style!r}")
    codec = get_codec()
    nodes = (
        _Singles(scenario, kind) if style == "single" else NodeGroup.from_scenario(scenario, kind)
    )
    timing = scenario.timing
    dt_h = timing.period_h
    period_ms = int(round(timing.period_s * 1000))
    ids = list(scenario.node_ids)
    pos = {nid: i for i, nid in enumerate(ids)}
    loads = LoadSet(scenario.nodes)
    params = PlantParams()
    lost = scenario.loss_ticks  # node -> first tick lost (math.inf: never)
    dead_from = [lost[nid] for nid in ids]
    soc = np.array([node.soc0 for node in scenario.nodes], dtype=float)
    power = np.zeros(len(ids))
    cmd_ids = {codec.frame_id("Cmd", nid): nid for nid in ids}
    n_ticks = timing.n_ticks + 1 if ticks is None else ticks
    run = IdealRun(ticks=0, node_s=0.0)
    for k in range(n_ticks):
        t_h = k * dt_h
        alive = np.array([k < d for d in dead_from])
        live = {nid for nid in ids if alive[pos[nid]]}
        load = loads(t_h)
        own = plant_frames(codec, ids, soc, load, alive, k, period_ms, lambda nid: False)
        started, cpu = time.perf_counter(), time.thread_time()
        answers: dict[int, list[can.Message]] = {}
        for msg in own:
            for nid, frames in nodes.deliver(msg, live).items():
                answers.setdefault(nid, []).extend(frames)
        replies = sorted(
            (m for nid in ids for m in answers.get(nid, ())), key=lambda m: m.arbitration_id
        )
        for msg in replies:
            nodes.deliver(msg, live)
        spent = time.perf_counter() - started
        run.node_s += spent
        run.tick_s.append(spent)
        run.tick_cpu_s.append(time.thread_time() - cpu)
        if record:
            run.frames.extend((m.arbitration_id, bytes(m.data)) for m in replies)
        if on_tick is not None:
            on_tick(k, answers)
        for msg in replies:
            cmd_node = cmd_ids.get(msg.arbitration_id)
            if cmd_node is not None:
                sig = codec.decode(msg).signals
                if sig["PowerSetpoint"] is not None:
                    power[pos[cmd_node]] = float(sig["PowerSetpoint"])
        power = np.where(alive, power, 0.0)
        soc = step_held(soc, power, dt_h, params)
        run.ticks = k + 1
    run.nodes = dict(nodes.nodes)
    return run


__all__ = ["STYLES", "IdealRun", "run_ideal"]
