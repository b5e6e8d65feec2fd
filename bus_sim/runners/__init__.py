"""Runners: one composition of {in-process, processes} x {lockstep, real time}.

:func:`run` starts the nodes (threads of this process, :mod:`bus_sim.runners.inprocess`, or
``bess-hil node`` processes, :mod:`bus_sim.runners.processes`), drives the tick engine
(:mod:`bus_sim.core`) with the clock of the mode and returns a
:class:`bus_sim.runners.result.RunResult`; :func:`run_sim` is the simulator alone against
nodes that run elsewhere (``bess-hil sim``). Both ask the capability table
(:mod:`.capabilities`) first: a mode, interface or feature it refuses is one line before any
bus is opened. Runners print nothing (the command line does); the process runner hands its
messages about its children to ``notify``. Also here: the channel a run logs and travels on
(:mod:`.channels`) and lockstep with ideal delivery, no bus (:mod:`.ideal`). May import
:mod:`bus_sim.core` and the layers below it; not :mod:`bus_sim.analysis` (beside it), the
campaigns or the command line.
"""

from __future__ import annotations

from contextlib import ExitStack
from importlib import import_module
from typing import TYPE_CHECKING, Any

from bus_sim.runners import capabilities

if TYPE_CHECKING:
    from bus_sim.runners.inprocess import run_in_loop, run_inprocess, run_realtime_inprocess
    from bus_sim.runners.processes import run_external, run_processes, zmq_broker
    from bus_sim.runners.result import RunResult
    from bus_sim.runners.simbus_lockstep import run_simbus
    from bus_sim.runners.simbus_processes import run_simbus_processes
    from bus_sim.runners.simbus_realtime import run_simbus_realtime

#: The runners and their modules, imported on first use (PEP 562): a ``bess-hil node``
#: process needs this package's bus helpers (:mod:`.buses`) and its capability table only,
#: not the engine, the log writer and the runners (about 0.13 s of CPU less per process).
_LAZY = {
    "run_in_loop": "inprocess", "run_inprocess": "inprocess",
    "run_realtime_inprocess": "inprocess", "run_external": "processes",
    "run_processes": "processes", "zmq_broker": "processes", "RunResult": "result",
    "run_simbus": "simbus_lockstep", "run_simbus_realtime": "simbus_realtime",
    "run_simbus_processes": "simbus_processes",
}  # fmt: skip


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def _entry(name: str) -> Any:
    """The runner ``name`` as this package has it now (imported on first use; a test's
    stand-in set on the package is taken as it is)."""
    return globals().get(name) or __getattr__(name)


def run(
    scenario,
    log_path: str,
    *,
    processes: bool = False,
    realtime=None,
    interface: str | None = None,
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

    ``interface="simbus"``: the simulated CAN bus, in-process: in lockstep
    (:mod:`bus_sim.runners.simbus_lockstep`) or on the wall clock
    (:mod:`bus_sim.runners.simbus_realtime`); with ``processes``, hosted by the simulator
    with the nodes in processes, in lockstep or on the host's wall clock
    (:mod:`bus_sim.runners.simbus_processes`). What the composition cannot run
    (:mod:`bus_sim.runners.capabilities`) is refused in one line before anything starts. No
    ``interface``: ``zmq`` (a ZeroMQ proxy of the run's own) with ``processes``, python-can's
    ``virtual`` bus otherwise.
    """
    if interface is None:
        interface = "zmq" if processes else "virtual"
    capabilities.check(
        capabilities.run_mode(processes, realtime is not None),
        interface,
        scenario,
        key_file=key_file,
        bus_options=bus_kwargs or (),
        channel=channel,
    )
    if interface == "simbus" and processes:  # hosted here: lockstep or the wall clock
        return _entry("run_simbus_processes")(
            scenario, log_path, channel=channel, estimator=estimator, progress=progress,
            key_file=key_file, reply_timeout_s=reply_timeout_s, notify=notify,
            sync_timeout_s=sync_timeout_s, realtime=realtime,
        )  # fmt: skip
    if interface == "simbus" and realtime is not None:
        return _entry("run_simbus_realtime")(scenario, log_path, realtime, estimator=estimator,
                                   progress=progress, channel=channel, key_file=key_file)  # fmt: skip
    if interface == "simbus":
        return _entry("run_simbus")(scenario, log_path, estimator=estimator, progress=progress,
                          channel=channel, key_file=key_file)  # fmt: skip
    if processes:
        return _entry("run_processes")(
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
            key_file=key_file,
        )
    with ExitStack() as stack:
        if interface == "zmq" and (not channel or start_broker):
            # as with --processes: a private proxy of ours, or one we start on the channel
            channel, _ = _entry("zmq_broker")(channel, start_broker, stack)
        return _entry("run_inprocess")(
            scenario,
            log_path,
            realtime=realtime,
            interface=interface,
            channel=channel,
            estimator=estimator,
            progress=progress,
            bus_kwargs=bus_kwargs,
            reply_timeout_s=reply_timeout_s,
            key_file=key_file,
        )


def run_sim(
    scenario,
    log_path: str,
    *,
    interface: str | None,
    channel: str | None,
    bus_factory=None,
    reply_timeout_s: float = 5.0,
    startup_timeout_s: float = 30.0,
    progress=False,
    notify=None,
    key_file: str | None = None,
    realtime=None,
    dut=None,
) -> RunResult:
    """The simulator alone against nodes started elsewhere (``bess-hil sim``), in lockstep or
    ``realtime`` (a :class:`bus_sim.core.realtime.RealtimeOptions`, ``sim --realtime``): what
    the capability table refuses there is one line before the bus is opened (``bus_factory()``,
    see :func:`bus_sim.runners.processes.run_external`; ``dut``: ``sim --dut``'s
    :class:`bus_sim.conformance.Conformance`)."""
    mode = "sim"
    if realtime is not None and SIM_REALTIME in capabilities.MODES:
        mode = SIM_REALTIME
    duts = dut.duts if dut is not None else ()
    capabilities.check(mode, interface, scenario, key_file=key_file, duts=duts)
    if interface == "simbus":  # the wire hosted here, in lockstep or on the wall clock
        if dut is not None:
            from dbc.errors import BusError

            raise BusError(
                "--dut with -i simbus: the conformance tap is not on the hosted wire yet; "
                "judge a DUT on -i zmq or socketcan"
            )
        return _entry("run_simbus_processes")(
            scenario, log_path, channel=channel, progress=progress, key_file=key_file,
            reply_timeout_s=reply_timeout_s, startup_timeout_s=startup_timeout_s,
            notify=notify, start_nodes_here=False, realtime=realtime,
        )  # fmt: skip
    return _entry("run_external")(
        scenario,
        log_path,
        interface=interface,
        channel=channel,
        bus_factory=bus_factory,
        reply_timeout_s=reply_timeout_s,
        startup_timeout_s=startup_timeout_s,
        progress=progress,
        notify=notify,
        key_file=key_file,
        realtime=realtime,
        dut=dut,
    )


#: The capability table's mode of ``bess-hil sim --realtime`` (until the table has it, the
#: lockstep ``sim`` mode's rules apply).
SIM_REALTIME = "sim_realtime"

__all__ = [
    "RunResult",
    "run",
    "run_external",
    "run_sim",
    "run_in_loop",
    "run_inprocess",
    "run_processes",
    "run_realtime_inprocess",
    "run_simbus",
    "run_simbus_processes",
    "run_simbus_realtime",
    "zmq_broker",
]
