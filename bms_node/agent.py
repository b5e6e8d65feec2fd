"""A node on a python-can bus: a thread that feeds received frames to a :class:`BmsNode`.

The agent owns nothing but the loop: ``bus.recv`` -> ``node.on_frame`` -> ``bus.send``. It is
started and stopped by whoever runs it (the in-process runner, or ``bess-hil node``), and
:meth:`NodeAgent.stop` joins the thread, so a stopped agent leaves no thread behind. The bus is
closed by its owner.

NMT (:mod:`dbc.nmt`): the frames the node queues on an NMT command (its boot-up after a
reset, its heartbeat on a state change) go out with its answers. With a ``sync_timeout_s`` the
agent stops the node by itself when no Sync came for that long, and after a pause of the process
longer than that discards what queued meanwhile (:mod:`bms_node.sync_watch`). After the end of
a run (``RunEnd``, :attr:`bms_node.node.BmsNode.run_ends`) no Sync is due: the watch is re-armed
(a node that stays waits for the next run without stopping itself).

Faults are not the agent's business: they sit in the bus it is given
(:class:`bus_sim.core.faultbus.FaultBus`), so the agent is the same in every mode.
"""

from __future__ import annotations

import threading
import time

import can

from bms_node.node import BmsNode
from bms_node.sync_watch import JUMP, SyncWatch, on_watch, send_watched


class AgentThread:
    """The thread of an agent: :meth:`start`, :meth:`stop` (joins it), :attr:`running`.

    Subclasses set ``node``, ``_stop`` and ``_thread`` (``threading.Event()`` and ``None``) in
    their constructor and implement ``_run``; ``thread_prefix`` names the thread
    ``<prefix>-<node id>``.
    """

    thread_prefix = "bms-node"
    node: BmsNode
    _stop: threading.Event
    _thread: threading.Thread | None

    def _run(self) -> None:  # pragma: no cover - implemented by subclasses
        raise NotImplementedError

    def start(self) -> None:
        self._thread = threading.Thread(
            target=self._run, name=f"{self.thread_prefix}-{self.node.node_id}", daemon=True
        )
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()


class NodeAgent(AgentThread):
    """Runs ``node`` on ``bus`` in a thread named ``bms-node-<id>``."""

    def __init__(
        self,
        node: BmsNode,
        bus: can.BusABC,
        poll_s: float = 0.05,
        sync_timeout_s: float | None = None,
    ) -> None:
        self.node = node
        self.bus = bus
        self.poll_s = poll_s
        self.watch = SyncWatch(sync_timeout_s)
        self.sent = 0
        self.received = 0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _run(self) -> None:
        node, bus, wants, watch = self.node, self.bus, self.node.wants, self.watch
        sync_id = node.codec.frame_id("Sync")
        ends = node.run_ends
        try:
            while not self._stop.is_set():
                msg = bus.recv(self.poll_s)
                now = time.monotonic()
                event = watch.check(now)
                if event is not None:
                    for frame in on_watch(event, watch, node, bus):
                        bus.send(frame)
                        self.sent += 1
                    if event == JUMP:
                        continue  # ``msg`` queued while the process slept: stale
                if msg is None:
                    continue
                self.received += 1
                if not wants(msg.arbitration_id):
                    continue
                if msg.arbitration_id == sync_id:
                    watch.synced(now)
                out = node.on_frame(msg)
                if node.run_ends != ends:  # the run ended: no Sync is due any more
                    ends = node.run_ends
                    watch.rearm()
                if out:
                    self.sent += send_watched(bus, out, watch, node)
        except BaseException as exc:  # reported by the runner, never swallowed
            self.error = exc
