"""Which Sync frames a receiver adopts as its clock: the Sync acceptance rule.

Sync (id 0x080) carries no CRC and no alive counter, so any 8-byte frame on its id decodes.
Every receiver (each node's :class:`bms_node.codec.FrameChecker`, a node's fault layer, the log
readers) judges a decoded Sync(tick, period) with :class:`SyncRule` against the last Sync it
accepted (``last``):

============================ ============================================================
period != the scenario's     dropped, ``sync_period`` (before the first Sync the expected
                             period is the scenario's when the receiver knows it, else
                             the first Sync's)
no Sync accepted yet         accepted: the receiver's clock starts there
tick == last + 1             accepted (the normal step); a pending jump is forgotten
tick == last                 dropped, ``sync_repeated``: never answered twice
tick behind last             dropped, ``sync_behind`` (out of sequence)
tick ahead by 2 or more      dropped, ``sync_ahead``, and remembered as a candidate jump;
                             adopted only when the next Sync is candidate + 1 (two Syncs
                             in a row agree on the new timeline; an in-sequence Sync
                             between them cancels the candidate)
============================ ============================================================

Ticks are compared modulo 2**32 (the DBC's Tick signal): ``behind`` means up to 2**31 back.

Why a jump needs a second Sync: a single forged Sync 16 ticks ahead, adopted on its own word,
moved every node's clock for good (the real Syncs then looked 15 ticks behind and were all
dropped: every node fell silent and was declared lost at once). With this rule a single frame
can at most be dropped; a receiver that really missed Syncs (a controller that was bus-off, a
stalled real-time node) re-joins the simulator's timeline one Sync later than it would have.
A forger who sends two consecutive ahead Syncs between two real ones still wins: only
authentication tells those apart (docs/DESIGN.md section 8).
"""

from __future__ import annotations

TICK_MODULUS = 2**32

SYNC_REPEATED = "sync_repeated"
SYNC_BEHIND = "sync_behind"
SYNC_AHEAD = "sync_ahead"
SYNC_PERIOD = "sync_period"
#: Every reason a Sync is dropped for, in the order of the table above.
SYNC_DROP_REASONS = (SYNC_PERIOD, SYNC_REPEATED, SYNC_BEHIND, SYNC_AHEAD)


class SyncRule:
    """One receiver's Sync sequence (see the module docstring).

    ``period_ms``: the scenario's Sync period (ms, as the frame carries it), or ``None`` to
    take the first accepted Sync's.
    """

    __slots__ = ("expected_period", "period_ms", "last", "candidate")

    def __init__(self, period_ms: float | None = None) -> None:
        self.expected_period = period_ms
        self.reset()

    def reset(self) -> None:
        """Forget the sequence (a node reset): the next Sync of the right period is taken."""
        self.period_ms = self.expected_period
        self.last: int | None = None
        self.candidate: int | None = None

    def judge(self, tick: int, period_ms: float) -> str | None:
        """``None``: adopt Sync(tick, period_ms) (the state moves on); else the drop reason."""
        if self.period_ms is not None and period_ms != self.period_ms:
            return SYNC_PERIOD
        last = self.last
        if last is None:
            self.period_ms, self.last, self.candidate = period_ms, tick, None
            return None
        delta = (tick - last) % TICK_MODULUS
        if delta == 1:
            self.last, self.candidate = tick, None
            return None
        if delta == 0:
            return SYNC_REPEATED
        if delta >= TICK_MODULUS // 2:
            return SYNC_BEHIND
        if self.candidate is not None and (tick - self.candidate) % TICK_MODULUS == 1:
            self.last, self.candidate = tick, None  # a second Sync confirms the jump
            return None
        self.candidate = tick
        return SYNC_AHEAD
