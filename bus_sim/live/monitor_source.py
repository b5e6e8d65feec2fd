"""Where ``bess-hil monitor``'s frames come from: a bus, or a log file, on a thread of its own.

:class:`BusSource` receives from an open python-can bus and feeds each frame to the model
with its wall time of arrival; :class:`LogSource` reads a log (any format python-can reads,
bess-hil's MCAP included) as fast as it can, with each frame's timestamp. Both hold
:attr:`Source.lock` while they feed, and the monitor holds it while it draws. The bus or log
is opened by the caller, before the terminal is taken over, so that a bad one is one line.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import can

from bus_sim.live.monitor_model import MonitorModel


class Source:
    """A thread feeding a :class:`MonitorModel` (see the module docstring)."""

    def __init__(self, model: MonitorModel, what: str) -> None:
        self.model = model
        self.what = what
        self.lock = threading.Lock()
        self.done = False
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._guarded, name=f"monitor {what}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5)
        self._close()

    def now(self) -> float:
        """The time the rates are taken at (a bus: now; a log: its last frame)."""
        return self.model.now

    def _guarded(self) -> None:
        try:
            self._run()
        except Exception as exc:  # noqa: BLE001 - shown on the screen, the monitor stays
            self.error = " ".join(str(exc).split()) or type(exc).__name__
        finally:
            self.done = True

    def _run(self) -> None:
        raise NotImplementedError

    def _close(self) -> None:
        pass


class BusSource(Source):
    """Frames of an open bus (shut down by :meth:`stop`)."""

    def __init__(self, model: MonitorModel, bus: can.BusABC, what: str) -> None:
        super().__init__(model, what)
        self.bus = bus

    def now(self) -> float:
        return time.monotonic()

    def _run(self) -> None:
        model, lock, bus = self.model, self.lock, self.bus
        while not self._stop.is_set():
            msg = bus.recv(0.1)
            if msg is None:
                continue
            with lock:
                model.feed(msg, time.monotonic())

    def _close(self) -> None:
        self.bus.shutdown()


class LogSource(Source):
    """Frames of a log file, read once."""

    def __init__(self, model: MonitorModel, path: str) -> None:
        super().__init__(model, path)
        self.path = path
        self.truncated: str | None = None

    def _run(self) -> None:
        from bus_sim.tools import replay as rp

        status = rp.ReplayResult()
        frames = rp.iter_log(self.path, status)
        try:
            for msg in frames:
                if self._stop.is_set():
                    break
                with self.lock:
                    self.model.feed(msg, float(msg.timestamp))
        finally:
            frames.close()
        if status.truncated:
            self.truncated = status.problem or "truncated"


def source_status(source: Source) -> str:
    """What the source is doing, for the status line."""
    if source.error is not None:
        return f"{source.what}: stopped: {source.error}"
    if isinstance(source, LogSource):
        if not source.done:
            return f"{source.what}: reading"
        cut = f" (truncated: {source.truncated})" if source.truncated else ""
        return f"{source.what}: end of log{cut}"
    return source.what


def open_source(model: MonitorModel, bus: Any = None, log: str | None = None, what: str = ""):
    """A :class:`BusSource` of ``bus`` or a :class:`LogSource` of ``log``."""
    if log is not None:
        return LogSource(model, log)
    return BusSource(model, bus, what)
