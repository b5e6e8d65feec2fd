"""``SimBus``: a python-can bus (one CAN controller) on a simulated :class:`Medium`.

The bus makes its controller's :class:`~bus_sim.simbus.port.Port`, attaches it to the medium
(a private one or the registry's shared one) and holds it: the medium keeps the transmit
state in it, the bus's options (``receive_own_messages``, ``receive_error_frames``,
``tx_fifo``, the listener) and ``offered_s`` read and write it.
"""

from __future__ import annotations

import queue
from typing import Any

import can
from can import BusABC, BusState, CanProtocol, Message

from . import registry
from .controller import Controller, ErrorState
from .medium import Medium, MediumError
from .port import Port, Sink

Listener = Sink


class SimBus(BusABC):
    """A controller on a simulated CAN channel; open it as ``can.Bus(interface="simbus", ...)``.

    ``channel``: the channel name; buses on the same name share the process-wide medium of
    that name unless ``medium=`` passes a private :class:`Medium` (its ``channel`` must be the
    same name). ``bitrate``, ``data_bitrate`` and ``clock`` configure a shared medium the
    first bus creates (a later bus must agree or leave them out); with ``medium=`` they must
    agree with it. ``fd`` marks the bus as CAN FD (its :attr:`protocol`); any bus may carry
    FD frames. ``receive_own_messages``: own frames come back (``is_rx`` False) when they
    leave the wire. ``receive_error_frames``: error frames on the wire are delivered as
    ``is_error_frame`` messages (they bypass ``can_filters``). ``tx_fifo``: this controller
    transmits its frames in send order (one transmit buffer, like a SocketCAN queue) instead
    of lowest identifier first among its own pending frames. ``auto_recover``: leave bus-off
    after 128 x 11 recessive bits (else only :meth:`restart`). ``listener``: see
    :meth:`set_listener`. ``name`` names the controller in the statistics. Other keyword
    arguments (python-can configuration such as ``timing``) are accepted and ignored.
    """

    def __init__(
        self,
        channel: Any = "simbus",
        can_filters: can.typechecking.CanFilters | None = None,
        receive_own_messages: bool = False,
        *,
        medium: Medium | None = None,
        bitrate: int | None = None,
        data_bitrate: int | None = None,
        clock: str | None = None,
        fd: bool = False,
        receive_error_frames: bool = False,
        tx_fifo: bool = False,
        auto_recover: bool = True,
        listener: Listener | None = None,
        name: str | None = None,
        **kwargs: object,
    ) -> None:
        self._medium: Medium | None = None
        self._queue: queue.SimpleQueue[Message | None] = queue.SimpleQueue()
        self._port = Port(
            self,
            Controller(name or f"{channel}:{id(self):x}", auto_recover),
            self._queue.put,
            receive_own_messages=bool(receive_own_messages),
            receive_error_frames=bool(receive_error_frames),
            tx_fifo=bool(tx_fifo),
        )
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self.channel = channel
        super().__init__(channel, can_filters=can_filters, **kwargs)
        settings = {
            k: v
            for k, v in (("bitrate", bitrate), ("data_bitrate", data_bitrate), ("clock", clock))
            if v is not None
        }
        try:
            if medium is None:
                self._medium = registry.open_shared(channel, self._port, **settings)
                self._shared = True
            else:
                if medium.channel != channel:
                    raise MediumError(
                        f"medium is channel {medium.channel!r}, the bus asks for {channel!r}"
                    )
                for k, v in settings.items():
                    if getattr(medium, k) != v:
                        raise MediumError(f"medium has {k}={getattr(medium, k)!r}, not {v!r}")
                medium.attach(self._port)
                self._medium = medium
                self._shared = False
        except MediumError as exc:
            self._is_shutdown = True
            raise can.CanInitializationError(f"simbus: {exc}") from exc
        self.channel_info = f"simulated CAN channel {channel!r} ({self._medium.bitrate} bit/s)"
        if listener is not None:
            self.set_listener(listener)

    # ------------------------------------------------------------------ options (in the port)
    @property
    def receive_own_messages(self) -> bool:
        """Own frames come back (``is_rx`` False) when they leave the wire."""
        return self._port.receive_own_messages

    @receive_own_messages.setter
    def receive_own_messages(self, value: bool) -> None:
        self._port.receive_own_messages = value

    @property
    def receive_error_frames(self) -> bool:
        """Error frames on the wire are delivered as ``is_error_frame`` messages."""
        return self._port.receive_error_frames

    @receive_error_frames.setter
    def receive_error_frames(self, value: bool) -> None:
        self._port.receive_error_frames = value

    @property
    def tx_fifo(self) -> bool:
        """This controller transmits its frames in send order (one transmit buffer)."""
        return self._port.tx_fifo

    @tx_fifo.setter
    def tx_fifo(self, value: bool) -> None:
        self._port.tx_fifo = value

    @property
    def offered_s(self) -> float:
        """Wire time (s) of the frames this bus offered (a driver may read and reset it)."""
        return self._port.offered_s

    @offered_s.setter
    def offered_s(self, value: float) -> None:
        self._port.offered_s = value

    # ------------------------------------------------------------------ python-can hooks
    @property
    def medium(self) -> Medium:
        """The medium this bus is attached to (its stats, its driver :meth:`Medium.run_until`)."""
        if self._medium is None:
            raise can.CanOperationError("simbus: bus is not open")
        return self._medium

    def _check_open(self) -> Medium:
        if self._is_shutdown or self._medium is None:
            raise can.CanOperationError("simbus: cannot operate on a closed bus")
        return self._medium

    def send(self, msg: Message, timeout: float | None = None) -> None:
        """Offer ``msg`` to the wire (copied; in lockstep it waits for the driver).

        A bus-off controller discards it (counted in its ``dropped``), as a controller
        that takes no part in the bus.
        """
        self._check_open().offer(self._port, msg)

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        self._check_open()
        try:
            msg = self._queue.get(timeout=timeout)
        except queue.Empty:
            return None, True
        return msg, True  # the acceptance filters ran at transmission

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """Acceptance filters in the controller: they decide at transmission who receives."""
        if self._medium is not None:
            self._medium.filters_changed()

    def set_listener(self, listener: Listener | None) -> None:
        """Deliver frames by calling ``listener(msg)`` synchronously at delivery (in
        arbitration order, in the thread that drives the medium) instead of queueing them
        for :meth:`recv`; ``None`` goes back to the queue. Receivers must not mutate the
        delivered message: one object is shared by all receivers of a frame."""
        self._port.sink = self._queue.put if listener is None else listener

    def flush_tx_buffer(self) -> None:
        """Discard this bus's frames that are not on the wire yet."""
        self._check_open().flush(self._port)

    def restart(self) -> None:
        """Host restart of the controller (e.g. after bus-off): error-active, TEC = REC = 0."""
        self._check_open().restart(self._port)

    @property
    def controller(self) -> Controller:
        """This bus's error counters and frame counts."""
        return self._port.ctrl

    @property
    def error_state(self) -> ErrorState:
        return self._port.ctrl.state

    @property
    def state(self) -> BusState:
        """ACTIVE (error-active), PASSIVE (error-passive) or ERROR (bus-off)."""
        return self._port.ctrl.state.bus_state

    @state.setter
    def state(self, new_state: BusState) -> None:
        if new_state is not BusState.ACTIVE:
            raise NotImplementedError("simbus: only BusState.ACTIVE (a restart) can be set")
        self.restart()

    def shutdown(self) -> None:
        """Leave the medium (pending frames are dropped); safe to call twice."""
        if self._is_shutdown:
            return
        super().shutdown()
        medium, self._medium = self._medium, None
        if medium is not None:
            if self._shared:
                registry.release(medium, self._port)
            else:
                medium.detach(self._port)
        self._queue.put(None)  # wake a recv() blocked in another thread

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        return [{"interface": "simbus", "channel": name} for name in registry.shared_channels()]
