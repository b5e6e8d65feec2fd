"""Compatibility names: the node-process runner is :mod:`bus_sim.runners.processes`."""

from __future__ import annotations

from bus_sim.core.bootup import wait_for_boot_ups
from bus_sim.runners.buses import bus_cli_args
from bus_sim.runners.processes import (
    BESS_HIL,
    TERM_GRACE_S,
    NodeProcess,
    RemoteServer,
    exit_description,
    free_port,
    run_processes,
    start_nodes,
    stop_nodes,
    wait_for_boot,
)
from bus_sim.runners.result import ProcessRunResult, RunResult

__all__ = [
    "BESS_HIL",
    "TERM_GRACE_S",
    "NodeProcess",
    "ProcessRunResult",
    "RemoteServer",
    "RunResult",
    "bus_cli_args",
    "exit_description",
    "free_port",
    "run_processes",
    "start_nodes",
    "stop_nodes",
    "wait_for_boot",
    "wait_for_boot_ups",
]
