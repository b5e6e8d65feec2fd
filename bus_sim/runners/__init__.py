"""Runners: one composition of {in-process, processes} x {lockstep, real time}.

:func:`run` starts the nodes (threads of this process, :mod:`bus_sim.runners.inprocess`, or
``bess-hil node`` processes, :mod:`bus_sim.runners.processes`), drives the tick engine
(:mod:`bus_sim.core`) with the clock of the mode and returns a
:class:`bus_sim.runners.result.RunResult`. Runners print nothing (the command line does);
the process runner hands its messages about its children to ``notify``. Also here: the
channel a run logs and travels on (:mod:`.channels`) and lockstep with ideal delivery, no bus
(:mod:`.ideal`). May import :mod:`bus_sim.core` and the layers below it; not
:mod:`bus_sim.analysis` (beside it), the campaigns or the command line.
"""

from __future__ import annotations

from contextlib import ExitStack

from bus_sim.runners.echoing import refuse_echoing
from bus_sim.runners.inprocess import run_in_loop, run_inprocess, run_realtime_inprocess
from bus_sim.runners.processes import run_processes, zmq_broker
from bus_sim.runners.result import RunResult
from bus_sim.runners.wire import run_simbus
from bus_sim.runners.wire_faults import refuse as refuse_wire_faults
from dbc.errors import BessHilError


def refuse_secured(scenario, key_file: str | None, where: str | None = None) -> None:
    """SecOC profiles, attack faults and key files run on the simulated bus only (for now):
    refused in one line for ``where`` (default: the composition bess-hil run was asked for)."""
    from bus_sim.faults.attacks import attack_specs

    if scenario.security.on or key_file is not None or attack_specs(scenario):
        raise BessHilError(
            "[security], attack faults and --key-file run on the simulated bus in lockstep "
            "(-i simbus, the default of bess-hil run) only" + (f", not in {where}" if where else "")
        )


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
    key_file: str | None = None,
    start_broker: bool | None = None,
    sync_timeout_s: float | None = None,
) -> RunResult:
    """Run ``scenario``: nodes in ``processes`` or threads, ``realtime``
    (a :class:`bus_sim.core.realtime.RealtimeOptions`) or lockstep (None). ``sync_timeout_s``:
    the node processes' Sync-silence time (:func:`bus_sim.runners.processes.run_processes`).

    ``interface="simbus"``: the simulated CAN bus (:mod:`bus_sim.runners.wire`), in-process
    lockstep only; the other compositions refuse it in one line, and refuse the
    ``wire_error`` fault, which needs it.
    """
    refuse_echoing(interface, "--processes" if processes else "bess-hil run")
    if interface == "simbus":
        if processes:
            raise BessHilError(
                "-i simbus with --processes: the simulated bus is in-process; "
                "use -i zmq (the default with --processes) or drop --processes"
            )
        if bus_kwargs:
            raise BessHilError(
                f"-i simbus: python-can bus options ({', '.join(sorted(bus_kwargs))}) are for "
                "other interfaces; the simulated bus takes [timing] bitrate from the scenario"
            )
        if realtime is not None:
            raise BessHilError(
                "-i simbus with --realtime: the simulated bus runs in lockstep; "
                "use -i virtual for real time"
            )
        return run_simbus(scenario, log_path, estimator=estimator, progress=progress,
                          channel=channel, key_file=key_file)  # fmt: skip
    refuse_secured(scenario, key_file)
    mode = "node processes" if processes else "in-process"
    if getattr(scenario, "communication", None) is not None and scenario.communication.event:
        raise BessHilError(
            f"[communication] est = 'event' runs on the simulated bus in lockstep only "
            f"(-i simbus, the default of bess-hil run), not {mode} on {interface}"
        )
    refuse_wire_faults(
        scenario, f"{mode} {'real time' if realtime is not None else 'lockstep'} on {interface}"
    )
    if processes:
        if interface == "virtual":
            interface = "zmq"  # the default bus across processes: a ZeroMQ proxy of ours
        return run_processes(
            scenario,
            log_path,
            interface=interface,
            channel=channel,
            bus_kwargs=bus_kwargs,
            remote_port=remote_port,
            start_broker=start_broker,
            estimator=estimator,
            reply_timeout_s=reply_timeout_s,
            progress=progress,
            realtime=realtime,
            notify=notify,
            sync_timeout_s=sync_timeout_s,
        )
    with ExitStack() as stack:
        if interface == "zmq" and (not channel or start_broker):
            # as with --processes: a private proxy of ours, or one we start on the channel
            channel, _ = zmq_broker(channel, start_broker, stack)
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
    "run_simbus",
]
