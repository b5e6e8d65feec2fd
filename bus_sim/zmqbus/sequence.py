"""Counting lost frames from the per-sender, per-topic sequence numbers."""

from __future__ import annotations

#: Sequence numbers wrap at 2**32.
MOD = 1 << 32
HALF = 1 << 31


class GapCounter:
    """Expected next sequence number per (topic, sender) key (the first 12 bytes of a frame).

    The sequence runs per sender *and* identifier, so a receiver subscribed to some
    identifiers only sees every frame of those and a gap means frames lost on the way
    (high-water mark of a socket reached, a dropped connection). A step backwards is counted
    as :attr:`reordered` (it cannot happen on one ZeroMQ pipe; it would mean a duplicate).
    """

    __slots__ = ("last", "lost", "received", "reordered")

    def __init__(self) -> None:
        self.last: dict[bytes, int] = {}
        self.lost = 0
        self.received = 0
        self.reordered = 0

    def see(self, key: bytes, seq: int) -> int:
        """Take one frame's sequence number; returns the frames lost just before it."""
        self.received += 1
        prev = self.last.get(key)
        self.last[key] = seq
        if prev is None:
            return 0
        gap = (seq - prev - 1) % MOD
        if gap == 0:
            return 0
        if gap >= HALF:
            self.reordered += 1
            return 0
        self.lost += gap
        return gap

    def restart(self) -> None:
        """Forget the expected numbers (after the subscriptions changed); counts stay."""
        self.last.clear()
