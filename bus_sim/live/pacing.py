"""Between two ticks of a live run: pace a lockstep run to wall time, broadcast the time.

:class:`LivePacer` is the run's progress display as the runners take it (an object with
``update(t_h, frames)`` and ``close(t_h, frames)``, bus_sim/runners/buses.py): every clock
calls it once per finished tick, outside the tick's work (bus_sim/core/drive.py), so what
it does there changes nothing in the run but its speed. It broadcasts the tick's simulated
time to the live view's clients, passes the call on to the progress bar it wraps, and with
``time_scale`` (a lockstep run, ``--live --time-scale S``) sleeps until tick k + 1 is due:
``k + 1`` periods / S of wall time after tick 0. A run slower than that is not waited for
(it runs flat out). The log of a paced lockstep run is the log of the same run flat out,
byte for byte: a lockstep tick waits for every answer whatever the wall time, the
timestamps are simulated time, and the chunks close by size only.
"""

from __future__ import annotations

import time
from typing import Any

from bus_sim.live.server import LiveServer


class LivePacer:
    """See the module docstring. ``inner``: the progress bar (or None)."""

    def __init__(
        self,
        inner: Any,
        server: LiveServer,
        *,
        period_s: float,
        time_scale: float | None = None,
        sleep=time.sleep,
        clock=time.monotonic,
    ) -> None:
        self.inner = inner
        self.server = server
        self.period_s = period_s
        self.time_scale = time_scale
        self._sleep = sleep
        self._clock = clock
        self._start: float | None = None  # wall time of tick 0
        self.slept_s = 0.0

    def update(self, t_h: float, frames: int) -> None:
        self.server.time(round(t_h * 3.6e12))
        if self.inner is not None:
            self.inner.update(t_h, frames)
        scale = self.time_scale
        if scale is None:
            return
        now = self._clock()
        if self._start is None:
            self._start = now - t_h * 3600.0 / scale
        due = self._start + (t_h * 3600.0 + self.period_s) / scale
        if due > now:
            self.slept_s += due - now
            self._sleep(due - now)

    def close(self, t_h: float, frames: int) -> None:
        self.server.time(round(t_h * 3.6e12), force=True)
        if self.inner is not None:
            self.inner.close(t_h, frames)
