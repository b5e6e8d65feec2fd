"""What a runner returns: the engine's counts plus how the run was composed."""

from __future__ import annotations

from dataclasses import dataclass, field

from bus_sim.core.liveness import LostNode
from bus_sim.core.result import BusRunResult


@dataclass
class RunResult:
    result: BusRunResult
    nodes: list = field(default_factory=list)  # bus_sim.runners.processes.NodeProcess
    lost: list[LostNode] = field(default_factory=list)
    interface: str = ""
    channel: str = ""
    server_url: str | None = None  # set when we started the python-can-remote server
    early_exits: dict[int, int] = field(default_factory=dict)  # node id -> exit code
    realtime: object | None = None  # bus_sim.core.realtime.RealtimeReport in real-time mode
    processes: bool = False  # nodes as bess-hil node processes (else threads of this process)
    messages: list[str] = field(default_factory=list)  # about node processes, as they came
    bus: list = field(default_factory=list)  # bus_sim.simbus.ChannelStats per simulated channel
