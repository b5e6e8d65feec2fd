"""Wire faults: which transmission attempts a medium destroys (bit error / CRC mismatch).

A wire fault is a callable ``fault(msg) -> bool`` asked once per transmission attempt with the
frame as offered (do not mutate it); True destroys that attempt: the receivers see a CRC
error, an error frame follows and the transmitter retries. This is the CAN layer, below any
payload check: the frame never reaches a receiver, unlike payload corruption above CAN.
"""

from __future__ import annotations

import random
from collections.abc import Callable

from can import Message

from dbc.errors import BessHilError


class WireFaultError(BessHilError, ValueError):
    """A wire fault that cannot be set up (bad probability, count)."""


class Corrupt:
    """Destroy attempts whose frame matches ``predicate``; at most ``times`` (None: always)."""

    __slots__ = ("predicate", "remaining", "hits")

    def __init__(self, predicate: Callable[[Message], bool], times: int | None = None) -> None:
        if times is not None and times < 0:
            raise WireFaultError(f"corrupt: times must be >= 0, not {times}")
        self.predicate = predicate
        self.remaining = times
        self.hits = 0

    def __call__(self, msg: Message) -> bool:
        if self.remaining == 0 or not self.predicate(msg):
            return False
        if self.remaining is not None:
            self.remaining -= 1
        self.hits += 1
        return True


class ErrorRate:
    """Destroy each attempt (of frames matching ``predicate``) with probability ``p``, seeded."""

    __slots__ = ("p", "predicate", "_rng", "hits")

    def __init__(
        self, p: float, seed: int = 0, predicate: Callable[[Message], bool] | None = None
    ) -> None:
        if not 0.0 <= p < 1.0:
            raise WireFaultError(f"error rate: probability must be in [0, 1), not {p}")
        self.p = p
        self.predicate = predicate
        self._rng = random.Random(seed)
        self.hits = 0

    def __call__(self, msg: Message) -> bool:
        if self.predicate is not None and not self.predicate(msg):
            return False
        if self._rng.random() < self.p:
            self.hits += 1
            return True
        return False
