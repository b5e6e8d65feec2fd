"""What a node that is not an object of the simulator's process reports: its state and counts.

The simulator of a run whose nodes are threads of its own process on the simulated bus reads
their objects (:mod:`bus_sim.runners.node_state`). Where nodes are threads on another bus or
``bess-hil node`` processes, each node's bus layer carries a :class:`StateTap`, and the node
hands a report (:func:`node_report`) to whoever runs it: a node thread's report is read
directly, a node process writes it as JSON to the file its ``--report PATH`` names, once, at
exit (also after an error; written whole or not at all, :func:`write_report`). The runner
takes the reports in (:func:`merge_reports`):

* ``state``: per tick the node answered, its internal estimates (Phat, Ehat), whether the
  answer carried an Est, the largest coupled |xi| per channel, as the node held them when it
  sent its Cmd. An event-triggered run's ``/node/state`` is made of them (the frames carry a
  node's estimates only at its events); a tick a node did not answer is null there.
* ``drops``: the node's dropped frames by reason (its checker's and its SecOC layer's);
  ``max_xi``: the largest |xi| per channel of the whole run;
* ``security``: its SecOC layer's counts and, in a run with attack faults, the digests of the
  frames it accepted (:meth:`bus_sim.core.secured.SecurityContext.merge_node`).

A node run by someone else (``bess-hil sim``) reports to nobody: the figures that need its
state are n/a there, and the summary says so.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from typing import Any

import can

from bus_sim.core.faultbus import FaultLayer

#: Version of the report's JSON form.
REPORT_FORMAT = 1
STATE_FIELDS = ("phat", "ehat", "est_sent", "xi_power", "xi_soc")


class StateTap(FaultLayer):
    """``inner`` (the node's fault layer) that records ``node``'s state at each Cmd it sends
    (the last frame of an answer: the node's estimates are those of the tick by then)."""

    def __init__(self, inner: FaultLayer, node) -> None:
        self.inner = inner
        self.node = node
        self.cmd_id = node.codec.frame_id("Cmd", node.node_id)
        self.ticks: dict[int, tuple] = {}

    def __getattr__(self, name: str):
        return getattr(self.inner, name)

    def __bool__(self) -> bool:
        return True

    def rx(self, msg: can.Message) -> list[can.Message]:
        return self.inner.rx(msg)

    def tx(self, msg: can.Message) -> list[can.Message]:
        node = self.node
        if msg.arbitration_id == self.cmd_id and node.last_tick is not None:
            xi_p, xi_e = node.step_xi
            self.ticks[int(node.last_tick)] = (
                float(node.phat), float(node.ehat), bool(node.est_sent_now),
                float(xi_p), float(xi_e),
            )  # fmt: skip
        return self.inner.tx(msg)

    def start_tick(self, tick: int) -> list[can.Message]:
        return self.inner.start_tick(tick)

    def state(self) -> dict[str, list]:
        ticks = sorted(self.ticks)
        out: dict[str, list] = {"ticks": ticks}
        for i, name in enumerate(STATE_FIELDS):
            out[name] = [self.ticks[k][i] for k in ticks]
        return out


def node_report(node, tap: StateTap | None = None, security=None) -> dict[str, Any]:
    """The report of ``node`` (a :class:`bms_node.node.BmsNode`): see the module docstring."""
    drops = Counter(node.drops)
    sec = None
    if security is not None:
        sec = security.node_report(node.node_id)
        drops.update(sec["drops"])
    return {
        "format": REPORT_FORMAT,
        "node": node.node_id,
        "drops": dict(sorted(drops.items())),
        "max_xi": [float(x) for x in node.run_max_xi],
        "state": tap.state() if tap is not None else None,
        "security": sec,
    }


def write_report(path: str, report: dict[str, Any]) -> None:
    """Write ``report`` to ``path`` whole or not at all (a temporary file renamed)."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(report, fh, separators=(",", ":"))
    os.replace(tmp, path)


def read_report(path: str) -> dict[str, Any] | None:
    """The report at ``path``; None when there is none (the node died before its exit) or it
    is not a report of this format."""
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("format") != REPORT_FORMAT:
        return None
    return data


def merge_reports(reports: dict[int, dict], result, scenario, log=None, security=None) -> None:
    """Take node reports (node id -> report) into ``result`` (a
    :class:`bus_sim.core.result.BusRunResult`: drops per node, run-long max |xi|), the
    simulator's SecOC context (``security``: node drops, forged frames accepted) and, for an
    event-triggered run, ``log``'s ``/node/state``."""
    for nid, rep in sorted(reports.items()):
        result.node_drops[nid] = Counter(rep.get("drops", {}))
        if security is not None and rep.get("security") is not None:
            security.merge_node(rep["security"])
    if reports:
        result.node_max_xi = {
            nid: tuple(float(v) for v in rep.get("max_xi", (0.0, 0.0)))
            for nid, rep in sorted(reports.items())
        }
    comm = getattr(scenario, "communication", None)
    if log is not None and comm is not None and comm.event:
        write_node_state(log, scenario, reports)


def write_node_state(log, scenario, reports: dict[int, dict]) -> None:
    """``/node/state`` of every tick any node answered, from the nodes' reports (null for a
    node that did not answer the tick, or sent no report)."""
    rows: dict[int, dict[int, tuple]] = {}
    for nid, rep in reports.items():
        state = rep.get("state") or {}
        for j, k in enumerate(state.get("ticks", [])):
            rows.setdefault(int(k), {})[nid] = tuple(state[f][j] for f in STATE_FIELDS)
    ids = list(scenario.node_ids)
    dt_h = scenario.timing.period_h
    for tick in sorted(rows):
        got = rows[tick]
        rec: dict[str, list] = {"node_ids": ids}
        for i, name in enumerate(STATE_FIELDS):
            rec[name] = [got[n][i] if n in got else None for n in ids]
        log.node_state(tick, tick * dt_h, rec)
