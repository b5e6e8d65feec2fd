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

One broker per ipc:// socket: ZeroMQ's ipc bind removes a socket file that is there and binds
a new one, so a second broker on the same path would take the first one's buses over (the
first keeps running, deaf) and remove both socket files when it ends. A broker therefore
claims each of its socket files first (:class:`IpcClaim`): an exclusive ``flock`` on a lock
file next to it (``PATH.pub.lock``, holding its pid; the kernel releases it when the process
dies, so a killed broker leaves nothing that blocks the next one), then a connect to the
socket (a live listener that holds no lock, e.g. another program, refuses as well). A broker
that finds either refuses in one line (:class:`BrokerError`) and touches nothing; tcp:// needs
none of this (the bind itself fails).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import socket
import stat
import struct
import threading
import uuid

import zmq

from .bus import DEFAULT_HWM
from .endpoints import endpoints, lock_path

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


class IpcClaim:
    """This process's claim on the ipc:// socket files ``paths`` (see the module docstring);
    :class:`BrokerError` naming the path and the other broker's pid when one is taken.
    :meth:`release` removes the socket files and the lock files (once)."""

    def __init__(self, channel: str, paths: list[str]) -> None:
        self.channel = channel
        self._held: list[tuple[str, int]] = []  # (socket path, lock file descriptor)
        try:
            for path in paths:
                self._held.append((path, self._lock(path)))
            for path in paths:
                self._check_free(path)
        except BaseException:
            self.release(remove_sockets=False)
            raise

    def _refuse(self, path: str, why: str) -> BrokerError:
        return BrokerError(
            f"broker on {self.channel!r}: ipc://{path} {why}: stop it or give another channel"
        )

    def _lock(self, path: str) -> int:
        lock = lock_path(path)
        while True:
            try:
                fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            except OSError as exc:
                raise BrokerError(
                    f"broker on {self.channel!r}: cannot create the lock file {lock}: "
                    f"{exc.strerror or exc}"
                ) from exc
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                pid = _read_pid(fd)
                os.close(fd)
                if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise BrokerError(
                        f"broker on {self.channel!r}: cannot lock {lock}: {exc.strerror or exc}"
                    ) from exc
                owner = f"pid {pid}" if pid else "another process"
                raise self._refuse(path, f"is served by another broker ({owner}, {lock})") from None
            # a broker closing meanwhile removes its lock file: lock the file that is there now
            try:
                same = os.stat(lock).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                os.ftruncate(fd, 0)
                os.write(fd, f"{os.getpid()}\n".encode())
                return fd
            os.close(fd)

    def _check_free(self, path: str) -> None:
        try:
            mode = os.stat(path).st_mode
        except FileNotFoundError:
            return
        except OSError as exc:
            raise self._refuse(path, f"cannot be checked ({exc.strerror or exc})") from None
        if not stat.S_ISSOCK(mode):  # ZeroMQ's bind would remove it
            raise self._refuse(path, "exists and is not a socket")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(1.0)
        try:
            probe.connect(path)
        except OSError:
            return  # nobody listens: a socket file left behind, ZeroMQ replaces it
        finally:
            probe.close()
        raise self._refuse(path, "has a live listener that holds no broker lock")

    def release(self, remove_sockets: bool = True) -> None:
        held, self._held = self._held, []
        for path, fd in held:
            if remove_sockets:
                with contextlib.suppress(OSError):
                    os.unlink(path)
            with contextlib.suppress(OSError):
                os.unlink(lock_path(path))  # while locked: see _lock
            os.close(fd)


def _read_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
        return int(text) if text.isdigit() else None
    except OSError:
        return None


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
        for path in self.endpoints.ipc_paths():
            os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        self._claim = IpcClaim(channel, self.endpoints.ipc_paths())  # before any socket
        before = _task_ids()
        self._ctx = zmq.Context()
        self._control_addr = f"inproc://broker-control-{uuid.uuid4().hex}"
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
            # every publisher sends the proxy every frame: a subscription then has one hop to
            # make (subscriber to the proxy, which ZmqBus.wait_ready's probe vouches for), not
            # a second one to each publisher, which nothing could vouch for
            xsub.send(b"\x01")
            control.bind(self._control_addr)
        except zmq.ZMQError as exc:
            for s in (xsub, xpub, control):
                s.close(linger=0)
            self._ctx.term()
            self._claim.release(remove_sockets=False)
            raise BrokerError(
                f"broker on {channel!r}: cannot bind {self.endpoints.pub} and "
                f"{self.endpoints.sub}: {exc}"
            ) from exc
        self._client = self._ctx.socket(zmq.REQ)
        self._client.linger = 0
        self._client.rcvtimeo = 5000
        self._client.connect(self._control_addr)
        self._lock = threading.Lock()
        self.native_id = 0  # the proxy thread's, set before it sets ``started``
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
        self._claim.release()  # the socket files and their lock files

    def __enter__(self) -> Broker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
