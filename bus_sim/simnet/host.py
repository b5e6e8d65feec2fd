"""``MediumHost``: a :class:`bus_sim.simbus.Medium` of this process that controllers in other
processes (or on other hosts) join over ZeroMQ.

The host binds a ROUTER socket on its endpoint (``ipc://PATH`` or ``tcp://HOST:PORT``). Each
client (:class:`bus_sim.simnet.client.RemoteSimBus`) says hello and gets a controller of its
own on the medium (a :class:`bus_sim.simbus.Port`: its TEC, REC, bus-off, its acceptance
filters evaluated on the wire); what it sends is offered from that controller, and what the
wire delivers to it is sent to it with the medium's timestamp. Wire faults
(:meth:`Medium.error_rate`) act on every controller alike.

**Lockstep: the answer barrier.** A client names the identifiers it *answers* (a node: the
Sync and NMT). When the lockstep medium has delivered such a frame to it, the host waits
(:meth:`Medium.on_delivered`, inside the slot, before the next arbitration) until the client
has acknowledged it: a client acknowledges a frame when it next asks for a frame (its answers
went out before). The answers of all the clients it waited for are then offered together, in
the order of the clients' ranks, at the delivery time of the frame they answer: they compete
in the arbitration that follows, as the answers of a listener in the same process would. So
node processes on the host give the frames, order and timestamps of nodes in the
simulator's process. A client silent for ``reply_timeout_s`` is not waited for again until
it acknowledges (counted in :attr:`timeouts`, reported to ``on_silent``). Under congestion
(:attr:`congested`, set by the clock) a client's answers replace its unsent older frames,
as the in-process nodes' do (counted in :attr:`overwritten`).

**Threads.** Only the thread that owns the host touches the socket: the caller
(:meth:`pump`, the lockstep driver) or the host's thread (:meth:`start`, a free-running or
wall-clock medium). A frame another thread's delivery hands a remote controller is queued
and the owner woken.
"""

from __future__ import annotations

import itertools
import os
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import cast

import can
import zmq

from bus_sim.simbus import Controller, Medium, Port, accepts

from . import protocol

#: High-water mark of the host's socket, messages (as the zmq interface's).
HWM = 1_000_000


class HostError(OSError):
    """A host that cannot bind its endpoint (one line)."""


class _Owner:
    """What the medium's routes read of a remote controller: its acceptance filters."""

    __slots__ = ("filters",)

    def __init__(self) -> None:
        self.filters: list | None = None


class RemoteController:
    """One client of the host: its identity, its controller's port, its barrier state."""

    def __init__(self, identity: bytes, order: int) -> None:
        self.identity = identity
        self.order = order
        self.name = f"remote{order}"
        self.rank = 0
        self.answers: frozenset[int] = frozenset()
        self.answer_all = False
        self.options: dict[str, bool] = {}
        self.owner = _Owner()
        self.port: Port | None = None
        self.seq = 0
        self.awaiting: int | None = None
        self.responsive = True
        self.batch: list[can.Message] = []
        self.heard = False  # relay: it sent a frame (it has started)

    @property
    def key(self) -> tuple[int, int]:
        return (self.rank, self.order)

    def configure(self, config: dict) -> None:
        if "name" in config:
            self.name = str(config["name"])
        if "rank" in config:
            self.rank = int(config["rank"])
        if "filters" in config:
            self.owner.filters = config["filters"] or None
        if "answers" in config:
            answers = config["answers"]
            self.answer_all = answers == "all"
            self.answers = frozenset() if self.answer_all else frozenset(map(int, answers or ()))
        for key in ("receive_own_messages", "receive_error_frames", "tx_fifo"):
            if key in config:
                self.options[key] = bool(config[key])
                if self.port is not None:
                    setattr(self.port, key, bool(config[key]))

    def answers_to(self, msg: can.Message) -> bool:
        return (self.answer_all or msg.arbitration_id in self.answers) and self.responsive


class MediumHost:
    """``medium`` hosted on ``endpoint`` (see the module docstring); a context manager."""

    def __init__(
        self,
        endpoint: str,
        medium: Medium | None = None,
        *,
        channel: str = "bess0",
        bitrate: int = 0,
        reply_timeout_s: float = 5.0,
        on_silent: Callable[[RemoteController], None] | None = None,
    ) -> None:
        try:
            self.endpoint = protocol.check_endpoint(endpoint)
        except ValueError as exc:
            raise HostError(str(exc)) from exc
        self.reply_timeout_s = reply_timeout_s
        self.on_silent = on_silent
        self._ctx = zmq.Context()
        self._sock = self._ctx.socket(zmq.ROUTER)
        self._sock.linger = 0
        self._sock.sndhwm = self._sock.rcvhwm = HWM
        try:
            self._sock.bind(self.endpoint)
        except zmq.ZMQError as exc:
            self._ctx.destroy(linger=0)
            raise HostError(f"simulated bus host on {self.endpoint}: {exc}") from exc
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._poller = zmq.Poller()
        self._poller.register(self._sock, zmq.POLLIN)
        self._poller.register(self._wake_r.fileno(), zmq.POLLIN)
        self._out: deque[tuple[bytes, bytes]] = deque()
        self._owner: int | None = threading.get_ident()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._orders = itertools.count(1)
        self.clients: dict[bytes, RemoteController] = {}
        self._awaited: set[RemoteController] = set()
        self._batching = False
        #: Set by the lockstep clock when the last slot ended with frames pending.
        self.congested = False
        #: Under congestion keep a client's unsent frames of identifiers it does not send
        #: anew (event-triggered Est: one transmit buffer per message).
        self.keep_unsent = False
        #: Unsent client frames replaced by the client's newer answers (congestion).
        self.overwritten = 0
        #: Wire time (s) of the frames the clients offered (read and reset by the clock).
        self.offered_s = 0.0
        #: Barrier waits that ended without a client's acknowledgement.
        self.timeouts = 0
        #: Messages that were no message of :mod:`.protocol` (skipped).
        self.malformed = 0
        #: Frames carried: delivered to clients, offered by clients.
        self.delivered = 0
        self.received = 0
        self._closed = False
        self.channel = str(medium.channel) if medium is not None else channel
        self.bitrate = medium.bitrate if medium is not None else bitrate
        #: Relay (no medium yet): the frames the clients sent, for :class:`RelayBus`.
        self._relayed: deque[can.Message] = deque()
        self._relay_ready = threading.Condition(threading.RLock())
        self.medium: Medium | None = None
        if medium is not None:
            self.use(medium)

    # ------------------------------------------------------------------ media
    def _lock(self):
        return self.medium._lock if self.medium is not None else self._relay_ready

    def use(self, medium: Medium) -> None:
        """Put every client on ``medium`` (new controllers: counters from zero, attached in
        the order of the clients' ranks); a medium used before keeps none of them."""
        old = self.medium
        with self._lock():
            for rc in self._unique():
                if rc.port is not None and old is not None:
                    old.detach(rc.port)
                rc.port = None
                rc.awaiting = None
                rc.batch = []
            self._awaited.clear()
            if old is not None:
                old.on_delivered = None
        self.channel, self.bitrate = str(medium.channel), medium.bitrate
        self.medium = medium
        medium.on_delivered = self._delivered
        with medium._lock:
            for rc in sorted(self._unique(), key=lambda c: c.key):
                self._attach(rc)

    def _unique(self) -> list[RemoteController]:
        """Each client once (:attr:`clients` maps both its sockets' identities)."""
        return [rc for key, rc in self.clients.items() if key == rc.identity]

    def _attach(self, rc: RemoteController) -> None:
        if self.medium is None:
            return  # relay: no controller yet
        rc.port = Port(
            rc.owner,  # type: ignore[arg-type]  # the routes read its filters only
            Controller(rc.name),
            self._sink(rc),
            **rc.options,
        )
        self.medium.attach(rc.port)

    def _sink(self, rc: RemoteController):
        def deliver(msg: can.Message) -> None:
            flags = 0
            if not msg.is_rx:
                flags = protocol.OWN
            elif not msg.is_error_frame and rc.answers_to(msg):
                flags = protocol.ANSWER
            rc.seq += 1
            if flags == protocol.ANSWER:
                rc.awaiting = rc.seq
                self._awaited.add(rc)
            self.delivered += 1
            self._send(rc.identity, protocol.frame(msg, rc.seq, flags))

        return deliver

    # ------------------------------------------------------------------ the socket
    def _send(self, identity: bytes, body: bytes) -> None:
        if threading.get_ident() == self._owner:
            try:
                self._sock.send_multipart((identity, body), zmq.NOBLOCK)
            except zmq.ZMQError:
                pass  # a client gone (or its queue full): it misses the frame
        else:
            self._out.append((identity, body))
            try:
                self._wake_w.send(b"\0")
            except (BlockingIOError, OSError):
                pass  # a wake-up is pending already

    def _flush_out(self) -> None:
        out = self._out
        while out:
            identity, body = out.popleft()
            try:
                self._sock.send_multipart((identity, body), zmq.NOBLOCK)
            except zmq.ZMQError:
                pass

    def pump(self, timeout_s: float = 0.0) -> None:
        """Take what the clients sent (waiting up to ``timeout_s`` for the first message);
        only the thread that owns the host calls it."""
        events = dict(self._poller.poll(max(0, int(timeout_s * 1e3)))) if timeout_s > 0 else {}
        if self._wake_r.fileno() in events:
            try:
                while self._wake_r.recv(4096):
                    pass
            except (BlockingIOError, OSError):
                pass
        self._flush_out()
        sock = self._sock
        with self._lock():
            while cast(int, sock.get(zmq.EVENTS)) & zmq.POLLIN:
                try:
                    parts = sock.recv_multipart(zmq.NOBLOCK)
                except zmq.Again:
                    break
                if len(parts) != 2:
                    self.malformed += 1
                    continue
                self._handle(parts[0], parts[1])
        self._flush_out()

    def _handle(self, identity: bytes, body: bytes) -> None:
        kind = body[:1]
        rc = self.clients.get(identity)
        try:
            if kind == protocol.HELLO:
                self._hello(identity, rc, protocol.parse_control(body))
                return
            if rc is None:
                self.malformed += 1
                return
            if kind == protocol.SEND:
                msg = protocol.parse_send(body)
                self.received += 1
                if self.medium is None:
                    rc.heard = True
                    self._relay(msg)
                elif self._batching:
                    rc.batch.append(msg)
                elif rc.port is not None:
                    self._offer(rc, msg)
            elif kind == protocol.ACK:
                seq = protocol.parse_ack(body)
                if rc.awaiting is not None and seq >= rc.awaiting:
                    rc.awaiting = None
                    self._awaited.discard(rc)
                if seq >= rc.seq:
                    rc.responsive = True
            elif kind == protocol.CONFIGURE:
                rc.configure(protocol.parse_control(body))
                if self.medium is not None:
                    self.medium.filters_changed()
            elif kind == protocol.FLUSH:
                if rc.port is not None and self.medium is not None:
                    self.medium.flush(rc.port)
            elif kind == protocol.BYE:
                self._bye(rc)
            else:
                self.malformed += 1
        except (ValueError, TypeError, KeyError, struct.error):
            self.malformed += 1

    def _hello(self, identity: bytes, rc: RemoteController | None, config: dict) -> None:
        if rc is None:
            # the client's receiving socket says hello; its sending socket (the same
            # identity, last byte "t") sends its frames, acknowledgements and settings
            rc = RemoteController(identity, next(self._orders))
            rc.configure(config)
            self.clients[identity] = rc
            self.clients[protocol.tx_identity(identity)] = rc
            self._attach(rc)
        else:
            rc.configure(config)
            if self.medium is not None:
                self.medium.filters_changed()
        welcome = {"channel": self.channel, "bitrate": self.bitrate}
        self._send(identity, protocol.control(protocol.WELCOME, welcome))

    def _bye(self, rc: RemoteController) -> None:
        self.clients.pop(rc.identity, None)
        self.clients.pop(protocol.tx_identity(rc.identity), None)
        self._awaited.discard(rc)
        if rc.port is not None and self.medium is not None:
            self.medium.detach(rc.port)
        rc.port = None

    def _offer(self, rc: RemoteController, msg: can.Message) -> None:
        assert rc.port is not None and self.medium is not None
        self.medium.offer(rc.port, msg)
        self.offered_s += self.medium.last_offer_s

    # ------------------------------------------------------------------ relay (no medium)
    def _relay(self, msg: can.Message) -> None:
        msg.channel = self.channel
        with self._relay_ready:
            self._relayed.append(msg)
            self._relay_ready.notify()

    def clear_relay(self) -> None:
        with self._relay_ready:
            self._relayed.clear()

    def relay_recv(self, timeout: float | None) -> can.Message | None:
        """Relay: the next frame a client sent (its sender's timestamp), or None; the
        owner's thread serves the clients meanwhile."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            with self._relay_ready:
                if self._relayed:
                    return self._relayed.popleft()
                left = 0.05 if deadline is None else deadline - time.monotonic()
                if left <= 0:
                    return None
                if threading.get_ident() != self._owner:
                    self._relay_ready.wait(min(left, 0.05))
                    continue
            self.pump(min(left, 0.05))

    def broadcast(self, msg: can.Message) -> None:
        """Relay: hand ``msg`` to every client that has sent a frame and whose filters take
        it (no wire, no arbitration: a run's start-up, as the zmq proxy carries it). A client
        still starting gets nothing yet (as a zmq bus not yet subscribed): a node announces
        itself when it starts, so the master's reset would only make a second boot-up, which
        a starved machine may send seconds after the first (two senders, to the boot-up
        wait)."""
        if not msg.timestamp:
            msg.timestamp = time.time()
        with self._lock():  # any thread (the host's serves the clients meanwhile)
            for rc in self._unique():
                if rc.heard and accepts(rc.owner.filters, msg.arbitration_id, msg.is_extended_id):
                    self._sink(rc)(msg)

    # ------------------------------------------------------------------ the barrier
    def _delivered(self, msg: can.Message) -> None:
        if self._awaited and self.medium is not None and self.medium.clock == "lockstep":
            self.wait_answers()

    def wait_answers(self) -> None:
        """Wait until every client the last deliveries await has acknowledged them (or
        ``reply_timeout_s`` passed), then offer their answers in rank order."""
        deadline = time.monotonic() + self.reply_timeout_s
        self._batching = True
        try:
            while self._awaited:
                left = deadline - time.monotonic()
                if left <= 0:
                    for rc in sorted(self._awaited, key=lambda c: c.key):
                        rc.responsive = False
                        rc.awaiting = None
                        self.timeouts += 1
                        if self.on_silent is not None:
                            self.on_silent(rc)
                    self._awaited.clear()
                    break
                self.pump(min(left, 1.0))
        finally:
            self._batching = False
        for rc in sorted(self._unique(), key=lambda c: c.key):
            if rc.batch:
                frames, rc.batch = rc.batch, []
                if rc.port is not None:
                    self._offer_answers(rc, frames)

    def _offer_answers(self, rc: RemoteController, frames: list[can.Message]) -> None:
        medium = self.medium
        assert rc.port is not None and medium is not None
        if self.congested:
            keep: list[can.Message] = []
            if self.keep_unsent:
                new = {m.arbitration_id for m in frames}
                keep = [m for m in medium.pending_of(rc.port) if m.arbitration_id not in new]
            before = medium.queued
            medium.flush(rc.port)
            for m in keep:
                medium.offer(rc.port, m)
            self.overwritten += before - medium.queued
        for m in frames:
            self._offer(rc, m)

    def settle(self, timeout_s: float) -> bool:
        """Wait until no delivered frame awaits an acknowledgement (True) or ``timeout_s``
        passed (False)."""
        deadline = time.monotonic() + timeout_s
        while self._awaited:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            if threading.get_ident() == self._owner:
                self.pump(min(left, 0.05))
            else:
                time.sleep(0.002)
        return True

    # ------------------------------------------------------------------ the host's thread
    def start(self) -> None:
        """Serve the clients from a thread of the host (a free-running or wall medium)."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._owner = None
        self._thread = threading.Thread(target=self._loop, name="simnet-host", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        self._owner = threading.get_ident()
        while not self._stop.is_set():
            self.pump(0.05)

    def stop(self) -> None:
        """Stop the host's thread; the caller's thread owns the host from now on."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            try:
                self._wake_w.send(b"\0")
            except (BlockingIOError, OSError):
                pass
            thread.join()
        self._owner = threading.get_ident()
        self._flush_out()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.stop()
        with self._lock():
            for rc in self._unique():
                self._bye(rc)
            if self.medium is not None:
                self.medium.on_delivered = None
        self._sock.close(linger=0)
        self._ctx.term()
        self._wake_r.close()
        self._wake_w.close()
        if self.endpoint.startswith("ipc://"):
            path = self.endpoint[len("ipc://") :]
            if path and not path.startswith("@"):
                try:
                    os.unlink(path)
                except OSError:
                    pass

    def __enter__(self) -> MediumHost:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RelayBus(can.BusABC):
    """The simulator's bus on a host without a medium yet (its start-up): what it sends goes
    to every client whose filters take it, it receives what the clients send, with their
    own timestamps (so a starved host does not make one node's heartbeats look like two
    senders'). It hears what the clients send from its opening on (as a zmq bus subscribed
    then). No wire, no arbitration, nothing logged."""

    def __init__(self, host: MediumHost) -> None:
        self.host = host
        host.clear_relay()  # what the clients sent before the bus opened is not heard
        self.channel_info = f"start-up relay of {host.endpoint}"
        super().__init__(channel=host.channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.host.broadcast(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.host.relay_recv(timeout), False
