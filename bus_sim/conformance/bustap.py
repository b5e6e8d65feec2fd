"""A python-can bus wrapper that shows every frame it carries to a listener (``bess-hil sim --dut``).

:class:`TapBus` sits between the simulator and its bus (under the engine's fault layer, so it
sees the frames as they are on the wire): each frame the simulator sends (its Meas, Sync, NMT
commands, RunEnd) and each frame it receives (every node's frames: on ZeroMQ the broker
forwards every frame to every subscriber, on a CAN interface the simulator hears the whole
bus) is handed to ``listener.sent(msg, wall_s)`` / ``listener.received(msg, wall_s)`` with
the monotonic wall time it crossed, before it goes on. Frames pass unchanged; closing the tap
leaves the wrapped bus open (its owner closes it).
"""

from __future__ import annotations

import time
from typing import Protocol

import can


class FrameListener(Protocol):
    """What a :class:`TapBus` tells about the frames it carries."""

    def sent(self, msg: can.Message, wall_s: float) -> None: ...

    def received(self, msg: can.Message, wall_s: float) -> None: ...


class TapBus(can.BusABC):
    """``bus`` with every frame shown to ``listener`` (see the module docstring)."""

    def __init__(self, bus: can.BusABC, listener: FrameListener) -> None:
        self.bus = bus
        self.listener = listener
        self.channel_info = f"tapped {getattr(bus, 'channel_info', bus)}"
        super().__init__(channel=getattr(bus, "channel", None))  # type: ignore[arg-type]

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self.bus.recv(timeout)
        if msg is not None:
            self.listener.received(msg, time.monotonic())
        return msg, True  # the wrapped bus filtered already

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)
        self.listener.sent(msg, time.monotonic())

    def shutdown(self) -> None:
        super().shutdown()  # the wrapped bus is its owner's to close

    @property
    def state(self) -> can.BusState:
        return self.bus.state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self.bus.state = new_state

    def fileno(self) -> int:
        return self.bus.fileno()
