"""A node's own rule for a silent bus or a paused process: stop by itself (NMT stopped).

:class:`SyncWatch` is asked by the node's agent on every pass of its receive loop:

* ``"jump"``: the loop did not run for longer than ``timeout_s`` of wall time (monotonic clock):
  the process was paused (SIGSTOP, a suspended machine) or starved. What queued meanwhile is
  stale (Syncs included): the agent discards it, the node stops by itself and waits for the
  NMT master (the simulator) to reset it.
* ``"silence"``: no Sync for longer than ``timeout_s`` since the last one the node heard (the
  simulator is gone or cut off): the node stops by itself; counted once per silence.

The agents check before every frame they send, too (:func:`send_watched`): a process stopped
in the middle of its answers does not send the rest of them, stale, when it resumes.

Both are the portable fallback of "no process outlives its run": a node whose simulator died
sends nothing but its heartbeat.
"""

from __future__ import annotations

import math
import time

import can

JUMP = "jump"
SILENCE = "silence"


class SyncWatch:
    """Sync-silence and clock-jump watch of one agent (``timeout_s`` None: never fires)."""

    def __init__(self, timeout_s: float | None) -> None:
        if timeout_s is not None and not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"sync timeout {timeout_s!r}: must be a positive number of seconds")
        self.timeout_s = timeout_s
        self.last_sync: float | None = None
        self.last_pass: float | None = None
        self.jumps = 0
        self.silences = 0
        self.discarded = 0  # received frames discarded after jumps
        self.dropped = 0  # answers not sent: the watch fired before them

    def synced(self, now: float) -> None:
        """A Sync arrived at ``now`` (monotonic s)."""
        self.last_sync = now

    def rearm(self) -> None:
        """The run ended (the node waits for the next one): no Sync is due until it starts."""
        self.last_sync = None

    def check(self, now: float) -> str | None:
        """One pass of the agent's loop at ``now``: :data:`JUMP`, :data:`SILENCE` or None."""
        timeout = self.timeout_s
        if timeout is None:
            return None
        last, self.last_pass = self.last_pass, now
        if last is not None and now - last > timeout:
            self.jumps += 1
            self.last_sync = None
            return JUMP
        if self.last_sync is not None and now - self.last_sync > timeout:
            self.silences += 1
            self.last_sync = None  # once per silence: the next Sync re-arms it
            return SILENCE
        return None


def discard_queued(bus: can.BusABC, limit: int = 1_000_000) -> int:
    """Receive and drop what is queued on ``bus`` now; returns how many frames."""
    n = 0
    while n < limit and bus.recv(0.0) is not None:
        n += 1
    return n


def on_watch(event: str | None, watch: SyncWatch, node, bus: can.BusABC) -> list[can.Message]:
    """What an agent does for a :meth:`SyncWatch.check` result: on a jump the queue is
    discarded; on either the node stops by itself. Returns the frames to send (the node's
    stopped heartbeat when its state changed)."""
    if event is None:
        return []
    if event == JUMP:
        watch.discarded += discard_queued(bus)
    return node.stop_self()


def send_watched(bus: can.BusABC, frames: list[can.Message], watch: SyncWatch, node) -> int:
    """Send ``frames``, checking the watch before each: once it fires, the rest (computed
    before the pause or the silence) are dropped and the node's stopped heartbeat goes out
    instead. Returns the number of frames sent."""
    sent = 0
    for i, frame in enumerate(frames):
        event = watch.check(time.monotonic())
        if event is not None:
            for beat in on_watch(event, watch, node, bus):
                bus.send(beat)
                sent += 1
            watch.dropped += len(frames) - i
            break
        bus.send(frame)
        sent += 1
    return sent
