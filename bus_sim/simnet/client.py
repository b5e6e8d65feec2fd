"""``RemoteSimBus``: a python-can bus whose controller sits on a simulated bus hosted by
another process (:class:`bus_sim.simnet.host.MediumHost`), e.g. the simulator of
``bess-hil run --processes -i simbus`` or ``bess-hil sim -i simbus -c ENDPOINT``.

It is what ``can.Bus(interface="simbus", channel="ipc://PATH")`` (or ``tcp://HOST:PORT``)
opens. Its acceptance filters are evaluated on the wire by the host, so only the frames they
accept cross the socket. In lockstep a client that *answers* frames (:meth:`answer`) is
waited for by the host after each such frame: it acknowledges a frame when it next asks for
one (:meth:`recv`), so whatever it sent in between is the frame's answer and joins the same
tick's arbitration. Two DEALER sockets: one receives (waited on by the receiving thread
alone), one sends under a lock (a node process sends from two threads).
"""

from __future__ import annotations

import copy
import os
import struct
import threading
import time
from collections import deque
from collections.abc import Iterable
from typing import Any, cast

import can
import zmq

from . import protocol

#: Seconds the constructor waits for the host's welcome (``ready_timeout``).
DEFAULT_READY_TIMEOUT_S = 10.0
#: Longest single wait on the receiving socket, s (a recv without timeout looks again).
POLL_S = 0.1


def _flag(value: Any) -> bool:
    if isinstance(value, str):
        return value.strip().lower() in ("1", "true", "yes", "on")
    return bool(value)


class RemoteSimBus(can.BusABC):
    """A controller on the simulated bus hosted at ``channel`` (``ipc://PATH`` or
    ``tcp://HOST:PORT``).

    ``bitrate`` / ``data_bitrate``, when given, must be the host's. ``receive_own_messages``,
    ``receive_error_frames`` and ``tx_fifo`` are :class:`bus_sim.simbus.SimBus`'s options,
    applied by the host's controller; ``name`` and ``rank`` name and order it (the order in
    which the host offers answers taken together); ``answers``: identifiers it answers (see
    :meth:`answer`). ``ready_timeout``: seconds to wait for the host at open (no host within
    it: :class:`can.CanInitializationError`). Counters: :attr:`frames_sent`,
    :attr:`frames_received`, :attr:`acks`.
    """

    def __init__(
        self,
        channel: str,
        can_filters: can.typechecking.CanFilters | None = None,
        receive_own_messages: bool = False,
        *,
        bitrate: int | str | None = None,
        data_bitrate: int | str | None = None,
        receive_error_frames: bool = False,
        tx_fifo: bool = False,
        fd: bool = False,
        name: str | None = None,
        rank: int | str = 0,
        answers: Iterable[int] | str | None = None,
        ready_timeout: float | str = DEFAULT_READY_TIMEOUT_S,
        **kwargs: Any,
    ) -> None:
        try:
            self.endpoint = protocol.check_endpoint(str(channel))
        except ValueError as exc:
            raise can.CanInitializationError(f"simbus: {exc}") from exc
        self.channel = self.endpoint
        self._lock = threading.RLock()  # the sending socket
        self._rx_lock = threading.RLock()  # the receiving socket
        self._queue: deque[tuple[can.Message, int, int]] = deque()
        self._ack: int | None = None
        self._connected = False
        self.frames_sent = 0
        self.frames_received = 0
        self.acks = 0
        self._can_protocol = can.CanProtocol.CAN_FD if _flag(fd) else can.CanProtocol.CAN_20
        self._ctx = zmq.Context()
        base = os.urandom(8)
        try:
            self._rx = self._ctx.socket(zmq.DEALER)  # hello, then the frames delivered
            self._tx = self._ctx.socket(zmq.DEALER)  # frames, acknowledgements, settings
            for sock, tag in ((self._rx, b"r"), (self._tx, b"t")):
                sock.linger = 1000
                sock.sndhwm = sock.rcvhwm = 1_000_000
                sock.identity = base + tag
                sock.connect(self.endpoint)
        except zmq.ZMQError as exc:
            self._ctx.destroy(linger=0)
            self._is_shutdown = True
            raise can.CanInitializationError(f"simbus channel {channel!r}: {exc}") from exc
        super().__init__(channel=self.endpoint, can_filters=can_filters, **kwargs)
        hello: dict[str, Any] = {
            "name": name or f"pid{os.getpid()}",
            "rank": int(rank),
            "filters": protocol.filters_json(self._filters),
            "receive_own_messages": _flag(receive_own_messages),
            "receive_error_frames": _flag(receive_error_frames),
            "tx_fifo": _flag(tx_fifo),
        }
        if answers is not None:
            hello["answers"] = answers if answers == "all" else sorted(map(int, answers))
        try:
            self.info = self._welcome(hello, float(ready_timeout))
            for key, value in (("bitrate", bitrate), ("data_bitrate", data_bitrate)):
                if value is not None and self.info.get(key) and int(value) != self.info[key]:
                    raise can.CanInitializationError(
                        f"simbus channel {channel!r}: the host's {key} is {self.info[key]}, "
                        f"not {int(value)}"
                    )
        except BaseException:
            self._ctx.destroy(linger=0)
            self._is_shutdown = True
            raise
        self._connected = True
        self.channel_info = (
            f"simulated CAN channel {self.info['channel']!r} ({self.info['bitrate']} bit/s) "
            f"hosted at {self.endpoint}"
        )

    def _welcome(self, hello: dict[str, Any], timeout: float) -> dict[str, Any]:
        self._rx.send(protocol.control(protocol.HELLO, hello))
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not self._rx.poll(max(1, int(left * 1e3))):
                raise can.CanInitializationError(
                    f"simbus channel {self.endpoint!r}: no simulated bus answered within "
                    f"{timeout:g} s; start its host first (bess-hil sim -i simbus -c "
                    f"{self.endpoint})"
                )
            body = self._rx.recv()
            if body[:1] == protocol.WELCOME:
                return protocol.parse_control(body)
            if body[:1] == protocol.REFUSED:
                raise can.CanInitializationError(body[1:].decode("utf-8", "replace"))

    # ------------------------------------------------------------------ configuration
    def _control(self, kind: bytes, payload: dict[str, Any] | None = None) -> None:
        body = kind if payload is None else protocol.control(kind, payload)
        with self._lock:
            self._tx.send(body)

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        if self._connected:  # at open they travel with the hello
            self._control(protocol.CONFIGURE, {"filters": protocol.filters_json(filters)})

    def answer(self, ids: Iterable[int] | str, name: str | None = None, rank: int | None = None):
        """In lockstep the host waits, after delivering a frame of ``ids`` (``"all"``: any
        frame) to this bus, until it asks for its next frame: what it sent meanwhile answers
        that frame. ``name`` / ``rank``: the controller's name and order on the host."""
        config: dict[str, Any] = {"answers": ids if ids == "all" else sorted(map(int, ids))}
        if name is not None:
            config["name"] = name
        if rank is not None:
            config["rank"] = int(rank)
        self._control(protocol.CONFIGURE, config)

    # ------------------------------------------------------------------ frames
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._is_shutdown:
            raise can.CanOperationError("simbus: cannot operate on a closed bus")
        if not msg.timestamp:  # the sender's clock, as the zmq interface stamps it
            msg = copy.copy(msg)
            msg.timestamp = time.time()
        body = protocol.send(msg)
        with self._lock:
            try:
                self._tx.send(body)
            except zmq.ZMQError as exc:
                raise can.CanOperationError(f"simbus send: {exc}") from exc
            self.frames_sent += 1

    def flush_tx_buffer(self) -> None:
        """Discard this controller's frames not on the wire yet."""
        self._control(protocol.FLUSH)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """:meth:`can.BusABC.recv` without python-can's filter pass: the host filtered."""
        return self._recv_internal(timeout)[0]

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._is_shutdown:
            raise can.CanOperationError("simbus: cannot operate on a closed bus")
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._rx_lock:
            if self._ack is not None:  # the frame handed out last is handled: its answers
                with self._lock:  # went out before this, on the same socket
                    self._tx.send(protocol.ack(self._ack))
                self._ack = None
                self.acks += 1
            while True:
                if not self._queue:
                    self._take(0)
                if self._queue:
                    msg, seq, flags = self._queue.popleft()
                    if flags & protocol.ANSWER:
                        self._ack = seq
                    return msg, True
                left = POLL_S if deadline is None else deadline - time.monotonic()
                if left <= 0:
                    return None, True
                self._take(min(left, POLL_S))

    def _take(self, wait_s: float) -> None:
        """Queue what the receiving socket holds (waiting up to ``wait_s`` for it)."""
        sock = self._rx
        if wait_s > 0 and not sock.poll(max(1, int(wait_s * 1e3))):
            return
        while cast(int, sock.get(zmq.EVENTS)) & zmq.POLLIN:
            try:
                body = sock.recv(zmq.NOBLOCK)
            except zmq.Again:
                break
            if body[:1] != protocol.FRAME:
                continue
            try:
                msg, seq, flags = protocol.parse_frame(body)
            except (struct.error, ValueError):
                continue
            self.frames_received += 1
            self._queue.append((msg, seq, flags))

    def summary(self) -> str:
        return (
            f"{self.frames_sent} frames sent, {self.frames_received} received, {self.acks} answered"
        )

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        with self._lock:
            try:
                self._tx.send(protocol.BYE, zmq.NOBLOCK)
            except zmq.ZMQError:
                pass
            self._tx.close(linger=500)
        with self._rx_lock:
            self._rx.close(linger=0)
        self._ctx.term()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        return []
