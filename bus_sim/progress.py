"""Progress of a long run on stderr: simulated hours done and frames per second.

On a terminal a single self-overwriting line; otherwise (CI logs) one line per 10 % step.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    def __init__(
        self, total_h: float, label: str = "", stream: TextIO | None = None, enabled: bool = True
    ) -> None:
        self.total_h = total_h
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.started = time.perf_counter()
        self._last_draw = 0.0
        self._last_decile = -1

    def update(self, t_h: float, frames: int, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        frac = min(max(t_h / self.total_h, 0.0), 1.0) if self.total_h > 0 else 1.0
        decile = int(frac * 10)
        if self.tty:
            if not force and now - self._last_draw < 0.25:
                return
        elif not force and decile == self._last_decile:
            return
        self._last_draw, self._last_decile = now, decile
        elapsed = max(now - self.started, 1e-9)
        bar = "#" * int(frac * 30)
        text = (
            f"{self.label} [{bar:<30}] {t_h:6.2f}/{self.total_h:g} h  "
            f"{frames / elapsed:8.0f} frames/s  {elapsed:6.1f} s"
        )
        if self.tty:
            self.stream.write("\r" + text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self, t_h: float, frames: int) -> None:
        if self.tty or int(min(t_h / self.total_h, 1.0) * 10) != self._last_decile:
            self.update(t_h, frames, force=True)
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


class CountProgress:
    """Progress of a campaign on stderr: points done of the total, failures, elapsed, ETA.

    The ETA is the mean wall time per point done in this session times the points left (on a
    pool the points finish in parallel, so it is the pool's rate). Like :class:`Progress`: a
    self-overwriting line on a terminal, else one line per 10 % step.
    """

    def __init__(
        self, total: int, label: str = "", stream: TextIO | None = None, enabled: bool = True
    ) -> None:
        self.total = total
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = enabled and total > 0
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.started = time.perf_counter()
        self._last_draw = 0.0
        self._last_decile = -1
        self._last_done = -1

    def update(self, done: int, failed: int = 0, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        frac = min(done / self.total, 1.0)
        decile = int(frac * 10)
        if not force and (
            now - self._last_draw < 0.25 if self.tty else decile == self._last_decile
        ):
            return
        self._last_draw, self._last_decile, self._last_done = now, decile, done
        elapsed = now - self.started
        eta = f"ETA {_clock(elapsed / done * (self.total - done))}" if done else "ETA --:--"
        bad = f", {failed} failed" if failed else ""
        text = (
            f"{self.label} [{'#' * int(frac * 30):<30}] {done}/{self.total} points{bad}  "
            f"{_clock(elapsed)} elapsed  {eta}"
        )
        self.stream.write(("\r" + text) if self.tty else text + "\n")
        self.stream.flush()

    def close(self, done: int, failed: int = 0) -> None:
        if self.tty or done != self._last_done:
            self.update(done, failed, force=True)
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _clock(seconds: float) -> str:
    """``m:ss`` or ``h:mm:ss``."""
    s = int(round(seconds))
    h, rest = divmod(s, 3600)
    return f"{h}:{rest // 60:02d}:{rest % 60:02d}" if h else f"{rest // 60}:{rest % 60:02d}"
