"""``Port``: one controller's place on a medium, the state the medium keeps for one bus.

A :class:`~bus_sim.simbus.SimBus` makes its port, hands it to the medium
(:meth:`Medium.attach <bus_sim.simbus.Medium.attach>`) and holds it; from then on the medium
owns the transmit state in it (the FIFO-held frames, whether a FIFO frame is in arbitration)
and drives the controller's counters. The bus only configures the port (delivery sink, own
echo, error frames, FIFO mode) and reads it back. The medium and the route table see buses
only through their ports, so they do not depend on the bus module; a port's ``owner`` is
the python-can bus itself, of which they read the public :attr:`can.BusABC.filters` only.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

from can import BusABC, Message

from .controller import Controller

Sink = Callable[[Message], Any]


class Port:
    """A controller's connection to a medium (see the module docstring).

    ``owner``: the bus (its acceptance ``filters``, its identity in :attr:`Medium.buses`);
    ``ctrl``: its error counters and frame counts; ``sink(msg)``: delivery (the bus's receive
    queue or its listener); ``receive_own_messages``, ``receive_error_frames``, ``tx_fifo``:
    as the bus's options; ``offered_s``: wire time of the frames offered through the port.
    ``txq`` and ``fifo_busy`` are the medium's: the frames a ``tx_fifo`` controller holds
    back while one of its frames is in arbitration.
    """

    __slots__ = (
        "owner",
        "ctrl",
        "sink",
        "receive_own_messages",
        "receive_error_frames",
        "tx_fifo",
        "offered_s",
        "txq",
        "fifo_busy",
    )

    def __init__(
        self,
        owner: BusABC,
        ctrl: Controller,
        sink: Sink,
        *,
        receive_own_messages: bool = False,
        receive_error_frames: bool = False,
        tx_fifo: bool = False,
    ) -> None:
        self.owner = owner
        self.ctrl = ctrl
        self.sink = sink
        self.receive_own_messages = receive_own_messages
        self.receive_error_frames = receive_error_frames
        self.tx_fifo = tx_fifo
        self.offered_s = 0.0
        self.txq: deque = deque()
        self.fifo_busy = False

    def __repr__(self) -> str:
        return f"Port({self.ctrl.name!r})"
