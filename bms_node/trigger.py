"""Event-triggered Est: when a node sends its estimates (docs/event_triggered.md).

A node in event mode sends ``Est`` at tick k only when

    k - k_sent >= max_silence                                         (a refresh), or
    |Phat_i(t_k) - Phat_i^s| > sigma * rho_power(t_k) * (1 - xi_i^power)  or
    |Ehat_i(t_k) - Ehat_i^s| > sigma * rho_soc(t_k) * (1 - xi_i^soc)        (an event),

or when it has sent nothing since its boot; ``Phat_i^s, Ehat_i^s`` are the values it last
sent *as its neighbours decode them* (the signal resolution of the DBC) and ``k_sent`` the tick
it sent them; ``xi_i^c`` is the largest |xi| the node's coupling saw on its edges in the step
just integrated (floored at 0 in ``1 - xi``): the threshold is a share of the funnel's margin
left, so it tightens as the funnel narrows and as an edge nears its boundary. Between events its neighbours hold the last value received, and the node couples
symmetrically: at the start of each step both ends of an edge use their own last-sent value
against the other's last-sent value (:func:`bms_node.kernel.integrate` with ``own``), so the
coupling cancels in pairs as in periodic mode.

Liveness does not depend on Est alone: a node sends its Heartbeat every ``heartbeat_ticks``
ticks, and a neighbour is live while it was heard (Est or Heartbeat) within
:func:`liveness_ticks`. With a SecOC profile on, only its authenticated Est counts (the
Heartbeat has no MAC), within ``max_silence - 1 + silence_ticks`` ticks.

This module is the one rule; the node (:class:`bms_node.node.BmsNode`) and the reference runner
(:mod:`bus_sim.reference.runner`) both call it, so their frames and their numbers agree bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

#: Communication modes of the Est message.
EST_MODES = ("periodic", "event")
#: Defaults of the [communication] table (checked on Case 1, docs/event_triggered.md).
DEFAULT_SIGMA = 0.24
DEFAULT_MAX_SILENCE = 60
#: A node's Heartbeat (and Diag) period, ticks (CiA 301 heartbeat; the node's default).
HEARTBEAT_TICKS = 10


@dataclass(frozen=True)
class Communication:
    """The scenario's ``[communication]`` table.

    est          "periodic" (every tick, today's behaviour) or "event"
    sigma        trigger threshold as a fraction of the funnel rho(t) of each channel
    max_silence  ticks: an event-triggered node sends its Est at least this often
    """

    est: Literal["periodic", "event"] = "periodic"
    sigma: float = DEFAULT_SIGMA
    max_silence: int = DEFAULT_MAX_SILENCE

    @property
    def event(self) -> bool:
        return self.est == "event"


#: Periodic Est: the communication of a scenario without a [communication] table.
PERIODIC = Communication()


def problems(comm: Communication) -> list[tuple[str, str]]:
    """Range checks of a :class:`Communication`: (field, reason) per problem (empty: valid)."""
    out = []
    if comm.est not in EST_MODES:
        out.append(("est", f"{comm.est!r} is not one of {', '.join(map(repr, EST_MODES))}"))
    if not (math.isfinite(comm.sigma) and 0.0 <= comm.sigma < 1.0):
        out.append(("sigma", f"sigma = {comm.sigma:g} must be in [0, 1) (a fraction of rho(t))"))
    if not 1 <= comm.max_silence <= 10_000:
        out.append(("max_silence", f"max_silence = {comm.max_silence} must be in 1..10000 ticks"))
    return out


def liveness_ticks(
    comm: Communication, silence_ticks: int, heartbeat_ticks: int, authenticated: bool = False
) -> int:
    """Ticks without any frame of a neighbour after which it is dropped from the sum.

    Periodic: ``silence_ticks`` (an Est every tick). Event mode: a live neighbour sends a frame
    (Est or Heartbeat) at least every ``g = min(max_silence, heartbeat_ticks)`` ticks, so it
    is dropped after ``g - 1 + silence_ticks`` silent ticks: never while it is alive and its
    frames arrive, and ``silence_ticks`` ticks after its longest legitimate silence.

    ``authenticated`` (a SecOC profile is on): liveness rests on authenticated frames only.
    The Heartbeat carries no MAC in any profile (anyone can keep a lost node alive with it),
    so only the Est counts and ``g = max_silence``: ``max_silence - 1 + silence_ticks``.
    """
    if not comm.event:
        return silence_ticks
    gap = comm.max_silence if authenticated else min(comm.max_silence, heartbeat_ticks)
    return gap - 1 + silence_ticks


def heartbeat_due(comm: Communication, tick: int, node_id: int, heartbeat_ticks: int) -> bool:
    """Does the node send its Diag and Heartbeat at ``tick``? Periodic: every node at the
    multiples of ``heartbeat_ticks``; event mode: staggered by node id (``(tick + id) %
    heartbeat_ticks == 0``), as free-running CANopen heartbeat timers are, so that a tick does
    not carry every node's Diag and Heartbeat at once."""
    offset = node_id if comm.event else 0
    return (tick + offset) % heartbeat_ticks == 0


def should_send(
    comm: Communication,
    tick: int,
    sent_tick: int | None,
    moved: tuple[float, float],
    rho: tuple[float, float],
    xi: tuple[float, float] = (0.0, 0.0),
) -> bool:
    """The trigger: True when the node sends its Est at ``tick`` (see the module docstring).

    moved  (|Phat - Phat^s|, |Ehat - Ehat^s|), the distance of the estimates from the values
           last sent; rho  (rho_power(t_k), rho_soc(t_k)), the funnels at the tick;
    xi     the node's largest coupled |xi| per channel over its edges in the step just done
    """
    if not comm.event or sent_tick is None or tick - sent_tick >= comm.max_silence:
        return True
    return any(d > comm.sigma * r * max(0.0, 1.0 - x) for d, r, x in zip(moved, rho, xi))


def as_sent(codec, node_id: int, phat: float, ehat: float, limit: float) -> tuple[float, float]:
    """(Phat, Ehat) as a neighbour decodes them from the Est frame (saturated at ``limit``,
    at the DBC's signal resolution): the own side of the symmetric coupling."""
    values = {
        "PowerEstimate": min(max(phat, -limit), limit),
        "SocEstimate": min(max(ehat, -limit), limit),
    }
    signals = codec.decode(codec.encode("Est", node_id, values)).signals
    return float(signals["PowerEstimate"]), float(signals["SocEstimate"])


def sigma_bound(lam: float, period_h: float) -> float:
    """Sufficient sigma for |xi| < 1 (docs/event_triggered.md, with its assumptions):
    e^{-lam P} / 4, ``lam`` the funnel's decay rate lambda (1/h), ``period_h`` the tick P (h)."""
    return math.exp(-lam * period_h) / 4.0


__all__ = [
    "Communication",
    "DEFAULT_MAX_SILENCE",
    "DEFAULT_SIGMA",
    "EST_MODES",
    "HEARTBEAT_TICKS",
    "PERIODIC",
    "as_sent",
    "heartbeat_due",
    "liveness_ticks",
    "problems",
    "should_send",
    "sigma_bound",
]
