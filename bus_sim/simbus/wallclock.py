"""The thread of a wall-clock medium: frames leave the wire when the wall clock says so.

A :class:`WallDriver` belongs to one ``clock="wall"`` :class:`~bus_sim.simbus.Medium`
(which starts it at its first ``send()`` and stops it when its last bus leaves). It holds the
medium's lock except while it waits; each time it looks (at wall time ``now``, epoch s) it
asks the medium's :meth:`~bus_sim.simbus.Medium.wall_step` to deliver the frame whose EOF has
ended and to put the next one on the wire, then waits until that frame's EOF ends, the
current load window closes, or a frame is offered to an idle wire.

Per window of wall time (:data:`WINDOW_S`, from the medium's schedule origin or the driver's
start) it appends a :class:`~bus_sim.simbus.stats.SlotStats` to ``medium.stats.slots``: wire
busy time in the window, frames delivered, of which late, and the frames that had waited longer
than a tick at the window's end (``backlog``). It measures its own cost: the thread's CPU
time (``cpu_s``, :func:`time.thread_time`) and how late it delivered frames after their EOF
ended on the wall clock (``lag_max_s``, ``lag_total_s`` over ``deliveries``).

This module knows the medium only through those methods (it comes before ``medium`` in the
package's import order).
"""

from __future__ import annotations

import threading
import time
from typing import Any

from .stats import SlotStats

#: Length of a load window, wall seconds.
WINDOW_S = 1.0
#: How long :meth:`WallDriver.stop` waits for the thread, s.
STOP_TIMEOUT_S = 5.0


class WallDriver(threading.Thread):
    """The delivery thread of the wall-clock ``medium`` (see the module docstring).

    ``wake``: the medium's condition (on its lock), notified when a frame is offered to an
    idle wire; ``window_s``: the load window, wall seconds.
    """

    def __init__(self, medium: Any, wake: threading.Condition, window_s: float = WINDOW_S):
        super().__init__(name=f"simbus-wire-{medium.channel}", daemon=True)
        self.medium = medium
        self.window_s = window_s
        self._wake = wake
        self._stopping = False
        self.cpu_s = 0.0  # CPU time of this thread, s (final once it has stopped)
        self.deliveries = 0  # frames (and error frames) taken off the wire
        self.lag_max_s = 0.0  # worst delay of a delivery after its EOF ended, wall s
        self.lag_total_s = 0.0
        self._win_start = time.time()
        self._base = (0.0, 0, 0)
        self.restart_windows(self._win_start)

    def restart_windows(self, origin_s: float) -> None:
        """Load windows from ``origin_s`` (epoch s) on; what came before is not recorded."""
        stats = self.medium.stats
        self._win_start = origin_s
        self._base = (self.medium.busy_until(origin_s), stats.frames, stats.late_frames)

    @property
    def lag_mean_s(self) -> float:
        return self.lag_total_s / self.deliveries if self.deliveries else 0.0

    def run(self) -> None:
        cpu0 = time.thread_time()
        medium = self.medium
        try:
            with self._wake:
                while not self._stopping:
                    now = time.time()
                    self._close_windows(medium.timeline(now))
                    leaving = medium.in_flight_until
                    t_next = medium.wall_step(now)
                    if leaving is not None and leaving <= now:
                        lag = now - leaving
                        self.deliveries += 1
                        self.lag_total_s += lag
                        if lag > self.lag_max_s:
                            self.lag_max_s = lag
                    window_end = self._win_start + self.window_s
                    until = window_end if t_next is None else min(t_next, window_end)
                    wait = until - time.time()
                    if wait > 0:
                        self._wake.wait(wait)
        finally:
            self.cpu_s = time.thread_time() - cpu0

    def _close_windows(self, t_s: float) -> None:
        """Record the windows that ended by ``t_s``, the wire's own time (behind the wall
        clock while the driver catches up, so a window holds the frames of its second)."""
        medium = self.medium
        stats = medium.stats
        while t_s >= self._win_start + self.window_s:
            end = self._win_start + self.window_s
            busy, frames, late = medium.busy_until(end), stats.frames, stats.late_frames
            busy0, frames0, late0 = self._base
            slot = SlotStats(
                self._win_start, end, busy - busy0, frames - frames0, late - late0,
                medium.overdue(end),
            )  # fmt: skip
            stats.slots.append(slot)
            self._base = (busy, frames, late)
            self._win_start = end

    def stop(self) -> None:
        """End the thread (a frame on the wire is not delivered) and wait for it."""
        with self._wake:
            self._stopping = True
            self._wake.notify()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(STOP_TIMEOUT_S)
