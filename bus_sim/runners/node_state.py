"""Log every node's internal state per tick beside the frames (event-triggered Est).

With event-triggered Est the frames carry a node's estimates only at its events, so metrics
taken from the frames alone would see held values. An in-process run has the node objects:
after each tick's frames the run writes their estimates on ``/node/state``
(:meth:`bus_sim.logs.runlog.RunLog.node_state`), which :func:`bus_sim.logs.log_trace.load_run` reads.
"""

from __future__ import annotations


def state_record(group, tick: int) -> dict:
    """The ``/node/state`` record of ``group``'s nodes at ``tick`` (null: did not answer)."""
    rec: dict = {"node_ids": [], "phat": [], "ehat": [], "est_sent": [], "xi_power": [],
                 "xi_soc": []}  # fmt: skip
    for nid, node in group.nodes.items():
        answered = node.last_tick == tick
        rec["node_ids"].append(nid)
        rec["phat"].append(float(node.phat) if answered else None)
        rec["ehat"].append(float(node.ehat) if answered else None)
        rec["est_sent"].append(bool(node.est_sent_now) if answered else None)
        rec["xi_power"].append(float(node.step_xi[0]) if answered else None)
        rec["xi_soc"].append(float(node.step_xi[1]) if answered else None)
    return rec


def log_node_state(engine, group, log) -> None:
    """After the ground truth of every tick, ``log`` the state of ``group``'s nodes."""
    truth = engine.truth

    def truth_and_state(tick, t_h, load, alive) -> None:
        truth(tick, t_h, load, alive)
        log.node_state(tick, t_h, state_record(group, tick))

    engine.truth = truth_and_state
