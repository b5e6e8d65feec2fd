"""A tap on an MCAP log being written: every channel and message, as the writer made them.

A :class:`Tap` is handed each channel when it is registered and each message right after it
went into the file, with the very bytes written (a live view serves those, it encodes
nothing again). It is called under the log's lock, so it sees the file's order; it must be
quick and must not raise (a slow tap slows the run, the log is the same either way).

:class:`~bus_sim.logs.runlog.RunLog` taps its log with the tap :func:`attached` around the
run (``bess-hil run/sim --live``), so the runners need not know about it: the first run log
opened in the block takes it (:func:`take`); with none attached, a log is written exactly as
without this module.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator, Mapping
from typing import Protocol


class Tap(Protocol):
    """What an MCAP log hands on (see the module docstring)."""

    def channel(
        self,
        channel_id: int,
        topic: str,
        message_encoding: str,
        schema_name: str,
        schema_encoding: str,
        schema: bytes,
        metadata: Mapping[str, str],
    ) -> None:
        """A channel of the log (``schema_name`` empty: a schemaless channel)."""

    def message(self, channel_id: int, log_time_ns: int, payload: bytes) -> None:
        """A message written on ``channel_id`` (log time in ns, the payload as written)."""


_lock = threading.Lock()
_current: Tap | None = None


def take() -> Tap | None:
    """The attached tap, for the run log being opened (None: none); handed out once, so
    another log opened in the same block is not tapped."""
    global _current
    with _lock:
        tap, _current = _current, None
    return tap


@contextlib.contextmanager
def attached(tap: Tap) -> Iterator[Tap]:
    """The first run log opened inside the block is tapped by ``tap`` (one per process)."""
    global _current
    with _lock:
        if _current is not None:
            raise RuntimeError("a tap is attached already (one live view per process)")
        _current = tap
    try:
        yield tap
    finally:
        with _lock:
            _current = None
