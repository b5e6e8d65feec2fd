"""One CAN controller's fault confinement (ISO 11898-1): error counters and error state.

Rules modelled (the ones a transmitter and a receiver of whole frames see):

- a transmit error (the controller's own frame destroyed on the wire) adds 8 to the
  transmit error counter (TEC); a successful transmission subtracts 1 (not below 0);
- a receive error (an error frame while the controller receives) adds 1 to the receive
  error counter (REC); a successful reception subtracts 1 (not below 0; from above 127 the
  REC goes back to 127);
- error-active while TEC and REC are both at most 127, error-passive above (an
  error-passive controller still transmits and receives; its error flags are recessive),
  bus-off when TEC exceeds 255: the controller takes no part in the bus (it neither
  transmits nor receives) until it recovers after 128 occurrences of 11 consecutive
  recessive bits on the bus (``auto_recover``) or is restarted by its host, both resetting
  TEC and REC to 0.

Not modelled: the +8 REC for a receiver that is first to flag an error, the error-passive
transmitter's 8-bit suspend-transmission time, acknowledgement errors (every frame is
acknowledged, even on a medium with one controller), overload frames.
"""

from __future__ import annotations

from enum import Enum

from can import BusState

#: TEC/REC above which a controller is error-passive.
PASSIVE_LIMIT = 127
#: TEC above which a controller is bus-off.
BUS_OFF_LIMIT = 255
#: Occurrences of 11 consecutive recessive bits a bus-off controller waits before recovering.
RECOVERY_SEQUENCES = 128


class ErrorState(Enum):
    """Fault-confinement state of a controller."""

    ERROR_ACTIVE = "error-active"
    ERROR_PASSIVE = "error-passive"
    BUS_OFF = "bus-off"

    @property
    def bus_state(self) -> BusState:
        """The python-can :class:`can.BusState` a bus in this state reports."""
        return _BUS_STATES[self]


_BUS_STATES = {
    ErrorState.ERROR_ACTIVE: BusState.ACTIVE,
    ErrorState.ERROR_PASSIVE: BusState.PASSIVE,
    ErrorState.BUS_OFF: BusState.ERROR,
}


class Controller:
    """Error counters, state and frame counts of one bus's controller on a medium.

    Lives on after its bus is shut down so the channel's statistics keep it.
    """

    __slots__ = (
        "name",
        "tec",
        "rec",
        "state",
        "auto_recover",
        "recovery_mark",
        "tx_frames",
        "rx_frames",
        "tx_errors",
        "rx_errors",
        "bus_off_count",
        "dropped",
        "attached",
    )

    def __init__(self, name: str, auto_recover: bool = True) -> None:
        self.name = name
        self.tec = 0
        self.rec = 0
        self.state = ErrorState.ERROR_ACTIVE
        self.auto_recover = auto_recover
        self.recovery_mark = 0.0  # recessive-sequence count of the medium at bus-off
        self.tx_frames = 0  # frames transmitted successfully
        self.rx_frames = 0  # frames delivered to this controller (after its filters)
        self.tx_errors = 0  # own frames destroyed on the wire
        self.rx_errors = 0  # error frames seen while receiving
        self.bus_off_count = 0
        self.dropped = 0  # frames discarded: offered or pending while bus-off
        self.attached = True

    @property
    def bus_off(self) -> bool:
        return self.state is ErrorState.BUS_OFF

    def _update(self) -> None:
        if self.tec > BUS_OFF_LIMIT:
            self.state = ErrorState.BUS_OFF
        elif self.tec > PASSIVE_LIMIT or self.rec > PASSIVE_LIMIT:
            self.state = ErrorState.ERROR_PASSIVE
        else:
            self.state = ErrorState.ERROR_ACTIVE

    def transmit_error(self) -> bool:
        """Count a destroyed own frame; True when this made the controller bus-off."""
        self.tx_errors += 1
        self.tec += 8
        was_off = self.bus_off
        self._update()
        if self.bus_off and not was_off:
            self.bus_off_count += 1
            return True
        return False

    def transmit_ok(self) -> None:
        self.tx_frames += 1
        if self.tec:
            self.tec -= 1
            self._update()

    def receive_error(self) -> None:
        self.rx_errors += 1
        self.rec += 1
        if self.rec == PASSIVE_LIMIT + 1:
            self._update()

    def receive_ok(self) -> None:
        """A frame was received correctly (whether or not the filters accept it)."""
        if self.rec > PASSIVE_LIMIT:
            self.rec = PASSIVE_LIMIT
            self._update()
        elif self.rec:
            self.rec -= 1

    def restart(self) -> None:
        """Back to error-active with cleared counters (recovery or a host restart)."""
        self.tec = 0
        self.rec = 0
        self.state = ErrorState.ERROR_ACTIVE

    def __repr__(self) -> str:
        return f"Controller({self.name!r}, {self.state.value}, TEC={self.tec}, REC={self.rec})"
