"""The simulated CAN bus across processes and hosts: one medium, controllers anywhere.

The medium (:class:`bus_sim.simbus.Medium`) lives in one process, its *host*
(:class:`MediumHost`: the simulator of ``bess-hil run --processes -i simbus`` and of
``bess-hil sim -i simbus``); node processes, ``bess-hil sim``'s external nodes and any
python-can program join it over ZeroMQ with the ``simbus`` interface and the host's endpoint
as channel::

    bus = can.Bus(interface="simbus", channel="ipc:///tmp/bess0")       # one host
    bus = can.Bus(interface="simbus", channel="tcp://127.0.0.1:5600")   # or across hosts

A channel without ``ipc://`` / ``tcp://`` is a medium of the process itself (the in-process
:class:`bus_sim.simbus.SimBus`). Every remote bus is a controller of its own on the host's
wire: arbitration, wire time, late frames, error frames, retransmission, TEC/REC, bus-off and
the run's wire faults act on its frames as on the frames of a controller in the host's
process. In lockstep the host waits for the answers of the controllers that answer a frame
(a barrier per frame, :mod:`.host`), so the wire's frames, their order and their timestamps
equal those of the nodes in the simulator's process.

Modules: :mod:`.protocol` (the messages; frames in :mod:`bus_sim.zmqbus.framing`'s format),
:mod:`.host` (:class:`MediumHost`), :mod:`.client` (:class:`RemoteSimBus`). This package may
import the two bus interfaces below it (:mod:`bus_sim.simbus`, :mod:`bus_sim.zmqbus`), the
protocol layer and python-can, nothing else of ``bus_sim``.
"""

from __future__ import annotations

from typing import Any

import can

from bus_sim.simbus import SimBus

from .client import RemoteSimBus
from .host import HostError, MediumHost, RelayBus, RemoteController
from .protocol import check_endpoint, is_remote


class SimBusInterface(can.BusABC):
    """The ``simbus`` python-can interface (its ``can.interface`` entry point): a
    :class:`RemoteSimBus` for a host's endpoint (``ipc://``, ``tcp://``), else the
    in-process :class:`bus_sim.simbus.SimBus`."""

    def __new__(cls, channel: Any = "simbus", *args: Any, **kwargs: Any):
        if is_remote(channel):
            return RemoteSimBus(channel, *args, **kwargs)
        return SimBus(channel, *args, **kwargs)

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        return SimBus._detect_available_configs()


__all__ = [
    "HostError",
    "MediumHost",
    "RelayBus",
    "RemoteController",
    "RemoteSimBus",
    "SimBusInterface",
    "check_endpoint",
    "is_remote",
]
