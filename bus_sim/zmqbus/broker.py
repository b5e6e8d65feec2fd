"""The proxy every ZeroMQ bus publishes into and subscribes from.

:class:`Broker` binds an XSUB socket on the channel's publish endpoint and an XPUB socket on
its subscribe endpoint (:mod:`bus_sim.zmqbus.endpoints`) and runs ZeroMQ's own proxy
(``zmq.proxy_steerable``, native code, the GIL released) in a thread of this process: frames
go from every publisher to every subscriber whose prefix subscriptions match, and the
subscriptions go the other way to the publishers (so ZeroMQ filters at the sender). The proxy
holds no state of its own beyond ZeroMQ's queues: a bus may connect and leave at any time.

    with Broker("ipc:///tmp/run/bus") as broker:     # or tcp://127.0.0.1:5555
        bus = can.Bus(interface="zmq", channel=broker.channel)

``bess-hil broker CHANNEL`` runs one on its own (:mod:`bus_sim.cli.broker_cmd`).
"""

from __future__ import annotations

import os
import struct
import threading
import uuid

import zmq

from .bus import DEFAULT_HWM
from .endpoints import endpoints

#: The counters of ``STATISTICS`` (libzmq's proxy), in its order.
STAT_KEYS = (
    "frontend_msgs_in",
    "frontend_bytes_in",
    "frontend_msgs_out",
    "frontend_bytes_out",
    "backend_msgs_in",
    "backend_bytes_in",
    "backend_msgs_out",
    "backend_bytes_out",
)


def _task_ids() -> set[int]:
    """The thread ids of this process (empty where /proc is not there)."""
    try:
        return {int(t) for t in os.listdir("/proc/self/task")}
    except OSError:
        return set()


class BrokerError(RuntimeError):
    """The proxy could not bind its endpoints (the message names them)."""


class Broker:
    """ZeroMQ's XPUB/XSUB proxy on ``channel``'s two endpoints, in a thread; a context manager.

    ``hwm``: high-water mark of both proxy sockets, frames (per connected bus).
    :attr:`native_id`: the proxy thread's id; :attr:`thread_ids`: it and the ZeroMQ I/O
    threads of the proxy's context (their CPU time: /proc/self/task/<id>/stat).
    """

    def __init__(self, channel: str, hwm: int = DEFAULT_HWM) -> None:
        self.channel = channel
        self.endpoints = endpoints(channel)
        self.hwm = hwm
        before = _task_ids()
        self._ctx = zmq.Context()
        self._control_addr = f"inproc://broker-control-{uuid.uuid4().hex}"
        for path in self.endpoints.ipc_paths():
            os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        xsub = self._ctx.socket(zmq.XSUB)
        xpub = self._ctx.socket(zmq.XPUB)
        control = self._ctx.socket(zmq.REP)
        try:
            xsub.rcvhwm = hwm
            xsub.sndhwm = hwm
            xpub.sndhwm = hwm
            xpub.rcvhwm = hwm
            xsub.linger = 0
            xpub.linger = 0
            control.linger = 0
            xsub.bind(self.endpoints.pub)
            xpub.bind(self.endpoints.sub)
            control.bind(self._control_addr)
        except zmq.ZMQError as exc:
            for s in (xsub, xpub, control):
                s.close(linger=0)
            self._ctx.term()
            raise BrokerError(
                f"broker on {channel!r}: cannot bind {self.endpoints.pub} and "
                f"{self.endpoints.sub}: {exc}"
            ) from exc
        self._client = self._ctx.socket(zmq.REQ)
        self._client.linger = 0
        self._client.rcvtimeo = 5000
        self._client.connect(self._control_addr)
        self._lock = threading.Lock()
        self.native_id: int | None = None
        started = threading.Event()

        def serve() -> None:
            self.native_id = threading.get_native_id()
            started.set()
            try:
                zmq.proxy_steerable(xsub, xpub, None, control)
            except zmq.ZMQError:
                pass  # context terminated
            finally:
                for s in (xsub, xpub, control):
                    s.close(linger=0)

        self._thread = threading.Thread(target=serve, name=f"zmq-broker {channel}", daemon=True)
        self._thread.start()
        started.wait()
        #: the threads of this proxy (Linux): its own and its ZeroMQ context's I/O threads,
        #: which move the bytes (their CPU is the proxy's: /proc/self/task/<id>/stat)
        self.thread_ids = sorted(_task_ids() - before) or [self.native_id]
        self.closed = False

    def statistics(self) -> dict[str, int]:
        """The proxy's counters: messages and bytes in and out of its frontend (XSUB, from
        the publishers) and backend (XPUB, to the subscribers: one per frame, ZeroMQ fans
        out behind it)."""
        with self._lock:
            self._client.send(b"STATISTICS")
            parts = self._client.recv_multipart()
        return {k: struct.unpack("=Q", v)[0] for k, v in zip(STAT_KEYS, parts)}

    def close(self) -> None:
        """Stop the proxy and remove its ipc:// socket files."""
        if self.closed:
            return
        self.closed = True
        with self._lock:
            try:
                self._client.send(b"TERMINATE")
                self._client.recv()
            except zmq.ZMQError:
                pass
        self._thread.join(5.0)
        self._client.close(linger=0)
        self._ctx.term()
        for path in self.endpoints.ipc_paths():
            try:
                os.unlink(path)
            except OSError:
                pass

    def __enter__(self) -> Broker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
