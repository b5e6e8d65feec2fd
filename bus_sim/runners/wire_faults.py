"""The ``wire_error`` fault: CAN errors on the simulated wire (below the E2E check).

A ``wire_error`` row destroys transmission attempts on the medium with probability ``rate``
(seeded by ``seed``) inside its window: the receivers see a CRC error, an error frame
follows, the sender retransmits, TEC/REC move and a sender whose TEC passes 255 goes bus-off
(:mod:`bus_sim.simbus.controller`). ``node``: only frames that node sends (its Est, Cmd,
Diag, Heartbeat); ``messages``: only those kinds (of every node, or of ``node``); neither:
every frame on the wire, Meas and Sync included. The window is in ticks of the run: the
medium's time ``origin_s + k * cycle_s`` starts tick k (lockstep: bus seconds from 0; on the
wall clock: epoch seconds from the real-time clock's first tick, ``cycle_s`` its period in wall
seconds). Only the simulated bus has a wire: :func:`refuse` names the fault and the mode for
every other one.
"""

from __future__ import annotations

import math

from bus_sim.faults.kinds import fault_specs
from dbc.codec import get_codec
from dbc.errors import BessHilError, ScenarioError

KIND = "wire_error"
_NODE_KINDS = ("Est", "Cmd", "Diag", "Heartbeat")


def refuse(scenario, mode: str) -> None:
    """One line naming the first ``wire_error`` fault when the run's ``mode`` has no wire."""
    specs = fault_specs(scenario, (KIND,))
    if specs:
        raise BessHilError(
            f"faults[{specs[0].index}] wire_error: CAN errors on the wire need the simulated "
            f"bus (-i simbus: in-process or hosted for node processes, lockstep or real time); "
            f"not available in {mode}"
        )


def apply(medium, scenario, cycle_s: float, origin_s: float = 0.0) -> list:
    """Add the scenario's ``wire_error`` faults to ``medium`` (tick k starts at ``origin_s +
    k * cycle_s`` of the medium's time, s); returns the wire faults."""
    slot = cycle_s
    codec = get_codec()
    out = []
    for spec in fault_specs(scenario, (KIND,)):
        p = spec.params  # hil_scenarios.faults.WireError
        rate = p.rate
        if rate >= 1.0:
            raise ScenarioError(
                scenario.source,
                f"faults[{spec.index}].rate",
                f"{rate} must be below 1 (a wire that destroys every frame carries nothing)",
            )
        kinds = p.messages  # None: every kind
        ids: set[int] | None = None
        if spec.node is not None or kinds is not None:
            nodes = [spec.node] if spec.node is not None else list(scenario.node_ids)
            ids = {codec.frame_id(k, n) for n in nodes for k in (kinds or _NODE_KINDS)}
        t0 = origin_s + spec.k0 * slot
        t1 = math.inf if math.isinf(spec.k1) else origin_s + spec.k1 * slot

        def hits(msg, ids=ids, t0=t0, t1=t1) -> bool:
            return t0 <= medium.now < t1 and (ids is None or msg.arbitration_id in ids)

        out.append(medium.error_rate(rate, seed=int(p.seed), predicate=hits))
    return out
