"""Which Sync frames a receiver adopts as its clock: the Sync acceptance rule.

Sync (id 0x080) carries no CRC and no alive counter, so any 8-byte frame on its id decodes.
Every receiver (each node's :class:`dbc.codec.FrameChecker`, a node's fault layer, the log
readers) judges a decoded Sync(tick, period) with :class:`SyncRule` against the last Sync it
accepted (``last``). Its timeline is *provisional* from its first Sync until a second Sync
agrees with it (``confirmed``):

============================ ============================================================
period != the scenario's     dropped, ``sync_period`` (before the first Sync the expected
                             period is the scenario's when the receiver knows it, else
                             the first Sync's: provisional like its tick, see below)
no Sync accepted yet         accepted at once, provisionally: the receiver's clock starts
                             there (a node answers it in the same tick)
tick == last + 1             accepted (the normal step); the timeline is confirmed; a
                             pending jump is forgotten
tick == last                 dropped, ``sync_repeated``: never answered twice
tick behind last             confirmed: dropped, ``sync_behind`` (out of sequence);
                             provisional: dropped, ``sync_behind``, and a candidate like a
                             jump (next row)
tick ahead by 2 or more      dropped, ``sync_ahead``, and remembered as a candidate jump;
                             adopted only when the next Sync is candidate + 1 (two Syncs
                             in a row agree on the new timeline; an in-sequence Sync
                             between them cancels the candidate); the adopted timeline
                             is confirmed
============================ ============================================================

Ticks are compared modulo 2**32 (the DBC's Tick signal): ``behind`` means up to 2**31 back.

Why a jump needs a second Sync: a single forged Sync 16 ticks ahead, adopted on its own word,
moved every node's clock for good (the real Syncs then looked 15 ticks behind and were all
dropped: every node fell silent and was declared lost at once). With this rule a single frame
can at most be dropped; a receiver that really missed Syncs (a controller that was bus-off, a
stalled real-time node) re-joins the simulator's timeline one Sync later than it would have.

Why the first Sync is provisional: it cannot wait for its confirmation (the lockstep simulator
sends the next Sync only when the nodes answered this one, and a node that joins a run under
way must answer the first Sync it hears), so it is adopted at once; but a forged Sync sent
before the first real one became every receiver's clock for good (the real Syncs all looked
behind it). A provisional timeline is therefore given up for any other one that two Syncs in
a row agree on, behind it as well as ahead: a forged first Sync costs the real timeline one
Sync (the first real Sync after it is the candidate, the second is adopted) and the receiver
answers the forged tick once. When a candidate replaces a provisional timeline,
:attr:`SyncRule.restarted` is true after :meth:`SyncRule.judge` adopted it: the receiver
starts again there as at a first Sync (a node integrates nothing over the dropped timeline's
gap). A confirmed jump is not a restart (the receiver missed Syncs of its own timeline).
Before the period is known (a receiver without the scenario's period) a Sync of another
period is a candidate too, with its own period.

A forger who sends two consecutive Syncs between two real ones (or two before the first real
one) still wins: only authentication tells those apart (docs/DESIGN.md section 8).
"""

from __future__ import annotations

TICK_MODULUS = 2**32

SYNC_REPEATED = "sync_repeated"
SYNC_BEHIND = "sync_behind"
SYNC_AHEAD = "sync_ahead"
SYNC_PERIOD = "sync_period"


class SyncRule:
    """One receiver's Sync sequence (see the module docstring).

    ``period_ms``: the scenario's Sync period (ms, as the frame carries it), or ``None`` to
    take the first accepted Sync's.

    State: ``last`` (tick of the last Sync accepted, ``None`` before the first), ``confirmed``
    (a second Sync agreed with ``last``'s timeline), ``candidate`` and ``candidate_period``
    (the last Sync dropped as a possible new timeline), ``restarted`` (the Sync :meth:`judge`
    adopted last replaced a provisional timeline).
    """

    __slots__ = (
        "expected_period",
        "period_ms",
        "last",
        "candidate",
        "candidate_period",
        "confirmed",
        "restarted",
    )

    def __init__(self, period_ms: float | None = None) -> None:
        self.expected_period = period_ms
        self.reset()

    def reset(self) -> None:
        """Forget the sequence (a node reset): the next Sync of the right period is taken,
        provisionally."""
        self.period_ms = self.expected_period
        self.last: int | None = None
        self.candidate: int | None = None
        self.candidate_period: float | None = None
        self.confirmed = False
        self.restarted = False

    def judge(self, tick: int, period_ms: float) -> str | None:
        """``None``: adopt Sync(tick, period_ms) (the state moves on); else the drop reason."""
        last = self.last
        if last is None:
            if self.period_ms is not None and period_ms != self.period_ms:
                return SYNC_PERIOD
            self.period_ms, self.last, self.candidate = period_ms, tick, None
            self.confirmed = self.restarted = False
            return None
        if period_ms != self.period_ms:
            if self.confirmed or self.expected_period is not None:
                return SYNC_PERIOD
            reason = SYNC_PERIOD  # the first Sync's period is provisional too
        else:
            delta = (tick - last) % TICK_MODULUS
            if delta == 1:
                self.last, self.candidate = tick, None
                self.confirmed, self.restarted = True, False
                return None
            if delta == 0:
                return SYNC_REPEATED
            if delta >= TICK_MODULUS // 2:
                if self.confirmed:
                    return SYNC_BEHIND
                reason = SYNC_BEHIND  # behind a provisional timeline: a candidate
            else:
                reason = SYNC_AHEAD
        if (
            self.candidate is not None
            and period_ms == self.candidate_period
            and (tick - self.candidate) % TICK_MODULUS == 1
        ):
            # a second Sync confirms the candidate: a jump of a confirmed timeline, or the
            # provisional timeline given up for this one (a restart)
            self.restarted = not self.confirmed
            self.period_ms, self.last, self.candidate = period_ms, tick, None
            self.confirmed = True
            return None
        self.candidate, self.candidate_period = tick, period_ms
        return reason
