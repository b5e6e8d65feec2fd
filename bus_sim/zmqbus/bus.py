"""``ZmqBus``: a python-can bus on a ZeroMQ proxy (see :mod:`bus_sim.zmqbus`)."""

from __future__ import annotations

import collections
import os
import struct
import threading
import time
from typing import Any, cast

import can
import zmq

from . import framing
from .endpoints import ChannelError, endpoints
from .sequence import GapCounter
from .subscriptions import ALL, topics

#: Default high-water mark of every socket, frames: 1 s of a saturated 1 Mbit/s CAN bus is
#: about 20,000 frames; this holds 50 s of it per pipe before ZeroMQ would drop.
DEFAULT_HWM = 1_000_000
#: Seconds the constructor waits for its subscriptions to reach the proxy.
DEFAULT_READY_TIMEOUT_S = 10.0
#: Interval between two probes while waiting, s.
PROBE_INTERVAL_S = 0.02


def _flag(value: Any) -> bool:
    if isinstance(value, str):
        return value.strip().lower() in ("1", "true", "yes", "on")
    return bool(value)


class ZmqBus(can.BusABC):
    """A CAN bus whose frames go through a ZeroMQ XPUB/XSUB proxy (:class:`Broker`).

    ``channel``: see :mod:`bus_sim.zmqbus.endpoints` (``ipc://PATH``, ``tcp://HOST:PORT``,
    ``PUB,SUB`` or a name). ``can_filters`` become ZeroMQ subscriptions
    (:mod:`bus_sim.zmqbus.subscriptions`). ``receive_own_messages``: a bus gets its own
    frames back (``is_rx=False``) only when True. ``hwm``: the high-water mark of both
    sockets, frames. ``ready_timeout``: seconds to wait in the constructor (and in
    :meth:`set_filters`) until the subscriptions reached the proxy; no proxy within it is a
    :class:`can.CanInitializationError`; 0 does not wait.

    Counters: :attr:`frames_sent`, :attr:`frames_received` (frames that reached this bus,
    own frames excluded), :attr:`frames_lost` (sequence gaps), :attr:`frames_reordered`,
    :attr:`frames_malformed` (ZeroMQ messages that are no frame of :mod:`.framing`, skipped);
    :meth:`stats` gives them as a dict. Options passed by python-can's tools that do not
    apply to a proxy (``bitrate``, ``fd``, ``data_bitrate``, ...) are accepted and ignored.
    """

    def __init__(
        self,
        channel: str,
        can_filters: can.typechecking.CanFilters | None = None,
        receive_own_messages: bool = False,
        hwm: int | str = DEFAULT_HWM,
        ready_timeout: float | str = DEFAULT_READY_TIMEOUT_S,
        fd: bool = False,
        **kwargs: Any,
    ) -> None:
        try:
            self.endpoints = endpoints(channel)
        except ChannelError as exc:
            raise can.CanInitializationError(str(exc)) from exc
        self.channel = str(channel)
        self.channel_info = f"ZeroMQ proxy {self.endpoints.pub} / {self.endpoints.sub}"
        self.receive_own_messages = _flag(receive_own_messages)
        self.hwm = int(hwm)
        self.ready_timeout = float(ready_timeout)
        self._can_protocol = can.CanProtocol.CAN_FD if _flag(fd) else can.CanProtocol.CAN_20
        self.sender = os.urandom(8)
        #: the probe topic of the current :meth:`wait_ready` round (None between rounds)
        self._probe_key: bytes | None = None
        self._probe_round = 0
        self._seq: dict[int, int] = {}  # topic -> next sequence number of our frames
        self._gaps = GapCounter()
        self._pending: collections.deque[can.Message] = collections.deque()
        self._send_lock = threading.Lock()
        self._recv_lock = threading.RLock()
        self._subscribed: set[bytes] = set()
        self._ready = False
        self._exact = False  # True when the subscriptions are the filters exactly
        self.frames_sent = 0
        self.frames_malformed = 0
        self._ctx = zmq.Context()
        try:
            self._pub = self._ctx.socket(zmq.PUB)
            self._pub.sndhwm = self.hwm
            self._pub.linger = 1000
            self._sub = self._ctx.socket(zmq.SUB)
            self._sub.rcvhwm = self.hwm
            self._sub.linger = 0
            self._pub.connect(self.endpoints.pub)
            self._sub.connect(self.endpoints.sub)
            self._flowing = False  # the last look found a frame
            self._poller = zmq.Poller()
            self._poller.register(self._sub, zmq.POLLIN)
        except zmq.ZMQError as exc:
            self._ctx.destroy(linger=0)
            self._is_shutdown = True  # nothing left to shut down
            raise can.CanInitializationError(
                f"zmq channel {channel!r}: {exc} ({self.channel_info})"
            ) from exc
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        if self.ready_timeout > 0 and not self._ready:
            try:
                self.wait_ready(self.ready_timeout)
            except can.CanOperationError as exc:
                self._ctx.destroy(linger=0)
                self._is_shutdown = True  # nothing left to shut down
                raise can.CanInitializationError(str(exc)) from exc

    # ------------------------------------------------------------------ counters
    @property
    def frames_received(self) -> int:
        return self._gaps.received

    @property
    def frames_lost(self) -> int:
        return self._gaps.lost

    @property
    def frames_reordered(self) -> int:
        return self._gaps.reordered

    def stats(self) -> dict[str, int]:
        """The bus's counters (frames sent, received, lost, reordered)."""
        return {
            "sent": self.frames_sent,
            "received": self.frames_received,
            "lost": self.frames_lost,
            "reordered": self.frames_reordered,
            "malformed": self.frames_malformed,
        }

    def summary(self) -> str:
        """The counters in one line (printed by node processes and runners)."""
        line = (
            f"{self.frames_sent} frames sent, {self.frames_received} received, "
            f"{self.frames_lost} lost (sequence gaps)"
        )
        return line + (f", {self.frames_malformed} malformed" if self.frames_malformed else "")

    # ------------------------------------------------------------------ subscriptions
    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        wanted = topics(filters)
        with self._recv_lock:
            for t in self._subscribed - wanted:
                self._sub.unsubscribe(t)
            for t in wanted - self._subscribed:
                self._sub.subscribe(t)
            changed = wanted != self._subscribed
            self._subscribed = wanted
            self._exact = ALL not in wanted
            if changed:
                self._gaps.restart()
                self._ready = False
        if changed and getattr(self, "_is_shutdown", True) is False and self.ready_timeout > 0:
            self.wait_ready(self.ready_timeout)

    def wait_ready(self, timeout: float = DEFAULT_READY_TIMEOUT_S) -> None:
        """Block until a probe sent by this bus came back through the proxy: its
        subscriptions (made before the probe) have then reached the proxy, so frames sent to
        it from now on are delivered (ZeroMQ subscribes asynchronously). Frames received
        meanwhile are kept for :meth:`recv`. :class:`can.CanOperationError` after ``timeout``."""
        deadline = time.monotonic() + timeout
        with self._recv_lock:
            if self._ready:
                return
            # a topic of this round only, subscribed after every subscription it vouches for:
            # the proxy takes one bus's (un)subscriptions in the order it made them, so once a
            # probe on this topic came back, the proxy has every earlier one too (a probe on a
            # topic subscribed long ago would pass before newer subscriptions had arrived)
            self._probe_round = (self._probe_round + 1) & 0xFFFF_FFFF
            body = framing.HEADER.pack(0xFFFF_FFFF, self.sender, self._probe_round, 0.0, 0, 0, 0)
            self._probe_key = body[: framing.KEY_LEN + 4]
            self._sub.subscribe(self._probe_key)
            try:
                self._await_probe(body, deadline, timeout)
            finally:
                self._sub.unsubscribe(self._probe_key)
                self._probe_key = None

    def _await_probe(self, body: bytes, deadline: float, timeout: float) -> None:
        """Send ``body`` every :data:`PROBE_INTERVAL_S` until it came back (``_ready``)."""
        # under ``_recv_lock``, held by :meth:`wait_ready`
        while not self._ready:
            now = time.monotonic()
            if now >= deadline:
                raise can.CanOperationError(
                    f"zmq channel {self.channel!r}: no proxy answered within {timeout:g} s "
                    f"({self.channel_info}); start one with: bess-hil broker {self.channel}"
                )
            with self._send_lock:
                self._pub.send(body)
            end = min(deadline, now + PROBE_INTERVAL_S)
            while not self._ready:
                left = end - time.monotonic()
                # poll takes whole ms: truncated here as pyzmq would truncate a float
                if left <= 0 or not self._sub.poll(int(left * 1e3)):
                    break
                msg = self._take(self._sub.recv())
                if msg is not None:
                    self._pending.append(msg)

    # ------------------------------------------------------------------ frames
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        t = framing.topic_int(msg.arbitration_id, msg.is_extended_id)
        ts = msg.timestamp or time.time()
        channel = b"" if msg.channel is None else str(msg.channel).encode("utf-8")[:255]
        with self._send_lock:
            seq = self._seq.get(t, 0)
            self._seq[t] = (seq + 1) & 0xFFFF_FFFF
            body = framing.encode(msg, self.sender, seq, ts, channel)
            try:
                self._pub.send(body)
            except zmq.ZMQError as exc:
                raise can.CanOperationError(f"zmq send: {exc}") from exc
            self.frames_sent += 1

    def _take(self, body: bytes) -> can.Message | None:
        """One received ZeroMQ message: the frame to deliver, or None (probe, own frame)."""
        if body[:4] == framing.PROBE_TOPIC:
            key = self._probe_key
            if key is not None and body[: len(key)] == key:  # this round's, not an older one
                self._ready = True
            return None
        own = body[4:12] == self.sender
        if own and not self.receive_own_messages:
            return None
        try:
            msg, seq = framing.decode(body, is_rx=not own)
        except (struct.error, ValueError):
            self.frames_malformed += 1  # not a frame of this format: skipped, counted
            return None
        if not own:
            self._gaps.see(body[: framing.KEY_LEN], seq)
        if msg.channel is None:
            msg.channel = self.channel
        return msg

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """:meth:`can.BusABC.recv`. When the subscriptions are the filters exactly (or there are
        no filters) a frame needs no second look: it is returned without python-can's
        per-frame filter pass and level-9 "Received" log record (a node process takes every
        frame here)."""
        if self._pending or not (self._exact or not self._filters):
            return super().recv(timeout)
        return self._recv_internal(timeout)[0]

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._pending:
            return self._pending.popleft(), False
        deadline = None if timeout is None else time.monotonic() + timeout
        readable = False  # the poller said a frame is queued
        while True:
            with self._recv_lock:
                if self._pending:
                    return self._pending.popleft(), False
                body = self._next(readable)
                readable = False
                if body is None:
                    left = 0.1 if deadline is None else deadline - time.monotonic()
                    if left <= 0:
                        return None, False
                    ms = int(min(left, 0.1) * 1e3)  # ZeroMQ polls in whole milliseconds
                    if ms < 1:
                        # less than a millisecond left: a poll would return at once (a busy
                        # loop until the deadline); sleep it out, then look once more
                        time.sleep(left)
                        body = self._next(False)
                        if body is None:
                            return None, False
                    else:
                        readable = bool(self._poller.poll(ms))
                        continue
                msg = self._take(body)
            if msg is not None:
                return msg, self._exact

    def _next(self, readable: bool) -> bytes | None:
        """The next queued ZeroMQ message, or None at once. While frames keep coming it just
        receives; once the queue ran empty it asks the socket first (``zmq.EVENTS``) instead
        of catching ``zmq.Again`` on every look: pyzmq builds that exception, with an import
        inside, which cost a waiting node process more than the frames it receives."""
        sub = self._sub
        if not (readable or self._flowing) and not cast(int, sub.get(zmq.EVENTS)) & zmq.POLLIN:
            return None
        try:
            body = sub.recv(zmq.NOBLOCK)
        except zmq.Again:
            self._flowing = False
            return None
        self._flowing = True
        return body

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        self._pub.close(linger=1000)
        self._sub.close(linger=0)
        self._ctx.term()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        return []
