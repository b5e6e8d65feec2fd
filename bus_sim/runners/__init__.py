"""Runners: one composition of {in-process, processes} x {lockstep, real time}.

:func:`run` starts the nodes (threads of this process, :mod:`bus_sim.runners.inprocess`, or
``bess-hil node`` processes, :mod:`bus_sim.runners.processes`), drives the tick engine
(:mod:`bus_sim.core`) with the clock of the mode and returns a
:class:`bus_sim.runners.result.RunResult`. Runners print nothing (the command line does);
the process runner hands its messages about its children to ``notify``.
"""

from __future__ import annotations

from bus_sim.runners.inprocess import run_in_loop, run_inprocess, run_realtime_inprocess
from bus_sim.runners.processes import run_processes
from bus_sim.runners.result import RunResult


def run(
    scenario,
    log_path: str,
    *,
    processes: bool = False,
    realtime=None,
    interface: str = "virtual",
    channel: str | None = None,
    estimator: str | None = None,
    reply_timeout_s: float = 5.0,
    progress=False,
    remote_port: int | None = None,
    bus_kwargs: dict | None = None,
    notify=None,
) -> RunResult:
    """Run ``scenario``: nodes in ``processes`` or threads, ``realtime``
    (a :class:`bus_sim.core.realtime.RealtimeOptions`) or lockstep (None)."""
    if processes:
        if interface == "virtual":
            interface = "remote"  # the default bus, across processes
        return run_processes(
            scenario,
            log_path,
            interface=interface,
            channel=channel,
            bus_kwargs=bus_kwargs,
            remote_port=remote_port,
            estimator=estimator,
            reply_timeout_s=reply_timeout_s,
            progress=progress,
            realtime=realtime,
            notify=notify,
        )
    return run_inprocess(
        scenario,
        log_path,
        realtime=realtime,
        interface=interface,
        channel=channel,
        estimator=estimator,
        progress=progress,
        bus_kwargs=bus_kwargs,
        reply_timeout_s=reply_timeout_s,
    )


__all__ = [
    "RunResult",
    "run",
    "run_in_loop",
    "run_inprocess",
    "run_processes",
    "run_realtime_inprocess",
]
