"""A node on a python-can bus: a thread that feeds received frames to a :class:`BmsNode`.

The agent owns nothing but the loop: ``bus.recv`` -> ``node.on_frame`` -> ``bus.send``. It is
started and stopped by whoever runs it (the in-process runner, or ``bess-hil node``), and
:meth:`NodeAgent.stop` joins the thread, so a stopped agent leaves no thread behind. The bus is
closed by its owner.

Fault injection hook: ``rx_filter(msg, node) -> bool`` is asked about every received frame the
node listens to; False loses the frame before the node sees it (counted in
:attr:`NodeAgent.rx_lost`), e.g. :class:`bus_sim.faults.RxLoss`. ``rx_hook(msg, node)``
(asked after ``rx_filter``) returns the frames to hand to the node in place of ``msg``, in
order: ``[msg]`` passes it, ``[]`` holds it back, more frames release held ones. It may be a
generator: each frame it yields is handled (and the node's answers sent) before it resumes, so
it can act after the node has handled a frame. ``tx_hook(frames, node)`` returns the frames to
send in place of the node's answers (e.g. with a fault applied). Both:
:class:`bus_sim.faults.NodeFaults`.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable

import can

from bms_node.node import BmsNode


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
        rx_filter: Callable[[can.Message, BmsNode], bool] | None = None,
        rx_hook: Callable[[can.Message, BmsNode], Iterable[can.Message]] | None = None,
        tx_hook: Callable[[list[can.Message], BmsNode], list[can.Message]] | None = None,
    ) -> None:
        self.node = node
        self.rx_filter = rx_filter
        self.rx_hook = rx_hook
        self.tx_hook = tx_hook
        self.rx_lost = 0
        self.bus = bus
        self.poll_s = poll_s
        self.sent = 0
        self.received = 0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _run(self) -> None:
        node, bus, wants, rx_filter = self.node, self.bus, self.node.wants, self.rx_filter
        rx_hook, tx_hook = self.rx_hook, self.tx_hook
        try:
            while not self._stop.is_set():
                msg = bus.recv(self.poll_s)
                if msg is None:
                    continue
                self.received += 1
                if not wants(msg.arbitration_id):
                    continue
                if rx_filter is not None and not rx_filter(msg, node):
                    self.rx_lost += 1
                    continue
                for frame in (msg,) if rx_hook is None else rx_hook(msg, node):
                    answers = node.on_frame(frame)
                    if answers and tx_hook is not None:
                        answers = tx_hook(answers, node)
                    for out in answers:
                        bus.send(out)
                        self.sent += 1
        except BaseException as exc:  # reported by the runner, never swallowed
            self.error = exc
