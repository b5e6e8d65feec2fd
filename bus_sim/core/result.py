"""What a run of the tick engine counted (:class:`BusRunResult`), whatever clock drove it."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field


@dataclass
class BusRunResult:
    ticks: int
    frames: int
    wall_s: float
    frame_counts: Counter = field(default_factory=Counter)  # by message kind
    drops: Counter = field(default_factory=Counter)  # frames the simulator could not decode
    #: the simulator's drops by the node the frame's id names: node id -> Counter of reasons
    sim_node_drops: dict = field(default_factory=dict)
    timeouts: int = 0  # (tick, node) pairs whose Cmd did not arrive in time (lockstep)
    log_path: str | None = None
    interrupted: bool = False
    meas_lost: int = 0  # Meas frames the simulator did not send (frame_loss)
    injected: int = 0  # frames sent by the ``inject`` hook
    node_drops: dict = field(default_factory=dict)  # node id -> Counter of its checker drops
    node_lost: dict = field(default_factory=dict)  # node id -> frames lost on receive
    node_faults: dict = field(default_factory=dict)  # node id -> its faults.kinds.NodeFaults
    fault_frames: Counter = field(default_factory=Counter)  # babble/spoof frames sent, by kind
    #: ``sim --dut``: DUT -> frames the simulator's fault rows at it changed, lost or sent, by
    #: "kind/Message" (bus_sim/conformance/dutfaults.py)
    dut_faults: dict[int, dict[str, int]] = field(default_factory=dict)
    security: dict | None = None  # SecOC counts (bus_sim.core.secured.SecurityContext.summary)
    foreign_syncs: int = 0  # frames on the Sync id the simulator did not send
    #: answers to stale Syncs dropped (node processes: bus_sim/core/engine.py), also per node
    #: in ``sim_node_drops`` as ``stale_answer``
    stale_answers: int = 0
    plant: Counter = field(default_factory=Counter)  # converter limit / watchdog onsets, by kind
    plant_ticks: Counter = field(default_factory=Counter)  # (BESS, tick) pairs they acted on
    #: ``[network]``: the network's figures (bus_sim.plant.network.NetworkRun.summary)
    network: dict | None = None
    #: ``[sensors]``: the nodes' own SoC estimates against the true SoC, ``max_abs`` (of
    #: soc_measured - soc over every node and tick), ``max_tick``, ``final`` (node -> error at
    #: the last tick); bus_sim/core/engine.py
    soc_error: dict | None = None
    #: node id -> (max |xi| power, max |xi| soc) over every sub-step of the run, from the
    #: node's own state (bms_node.node.BmsNode.run_max_xi: the quantity its Diag frames report
    #: interval by interval, but no frame a forger could send); a rebooted node's over all it
    #: computed. None when the nodes are not in this process (node processes).
    node_max_xi: dict[int, tuple[float, float]] | None = None

    def end_h(self, scenario) -> float:
        """Simulated time of the last tick this run reached, h (tick ``ticks - 1``)."""
        return max(self.ticks - 1, 0) * scenario.timing.period_h
