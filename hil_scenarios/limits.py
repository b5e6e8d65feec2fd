"""What a scenario may ask for: the ranges the DBC's signals can carry and what a machine can run.

The loader (:mod:`hil_scenarios.loader`) checks every field against these limits where it reads
it, so a value the bus cannot carry is a one-line error naming the field instead of an encode
error at tick 0. The signal ranges are read from :mod:`dbc.layout`, the one source of the DBC:

* ``timing.period_s`` travels as ``Sync.PeriodMs`` (a whole number of its unit, 1 ms, at least
  one unit: a PeriodMs of 0 would make the nodes integrate nothing);
* a load D_i travels as ``Meas.Load``, a set-point (at most the node's rating) as
  ``Cmd.PowerSetpoint``.

The machine limits: sub-steps per tick (:data:`MAX_SUBSTEPS`), ticks per run
(:data:`MAX_TICKS`), and a wall-time estimate for long horizons (:func:`wall_time_warning`).
"""

from __future__ import annotations

from dbc.layout import MESSAGES, Signal

#: Estimator sub-steps per tick at most: 500 x the default 20. More buys no accuracy (the
#: sub-step is then far below the stability estimate) and costs wall time in every node.
MAX_SUBSTEPS = 10_000

#: Lockstep node-ticks per wall second, measured (Case 1, 4 nodes on the simulated bus, 3601
#: ticks in 10.75 s on a busy 2-core machine): the basis of the wall-time warning.
NODE_TICKS_PER_S = 1_300.0
#: Warn when a run's estimated wall time exceeds this, s.
WARN_WALL_S = 3600.0


#: Gains (k, k_r, lambda, the comparators' k and alpha, beta), 1/h, and mu_max at most: far
#: beyond any stable sub-step (the loader warns from the stability estimate on), and small
#: enough that the stability estimate and every product of the kernel stay finite floats.
MAX_GAIN = 1e12
#: The prescribed-time exponent h at most (mu(t) = (t_p / (t_p - t))^h is capped at mu_max).
MAX_EXPONENT = 1e3


def funnel_max() -> float:
    """Widest funnel (rho0, rho_inf) that means anything: the span of the DBC's Est signals
    (a disagreement between two sent estimates is never larger)."""
    sig = signal("Est", "SocEstimate")
    return sig.maximum - sig.minimum


def signal(kind: str, name: str) -> Signal:
    """The DBC signal ``name`` of message ``kind`` (as :mod:`dbc.layout` defines it)."""
    for msg in MESSAGES:
        if msg.kind == kind:
            for sig in msg.signals:
                if sig.name == name:
                    return sig
    raise KeyError(f"{kind}.{name}")  # pragma: no cover - a layout change would show here


def _raw_max(sig: Signal) -> int:
    """Largest raw value that is a number (all ones is "not available" for an SNA signal)."""
    top = (1 << sig.length) - 1
    return top - 1 if sig.sna else top


#: Ticks of a run at most: the Sync's Tick signal counts 2^32 ticks before it wraps.
MAX_TICKS = _raw_max(signal("Sync", "Tick")) + 1


def period_range_s() -> tuple[float, float]:
    """(shortest, longest) period_s that ``Sync.PeriodMs`` carries, s."""
    sig = signal("Sync", "PeriodMs")
    lo = max(sig.minimum, sig.scale)  # at least one unit: PeriodMs 0 stops the nodes
    return lo / 1e3, min(sig.maximum, _raw_max(sig) * sig.scale + sig.offset) / 1e3


def period_units(period_s: float) -> float:
    """period_s in PeriodMs units (a whole number when the DBC carries it exactly)."""
    return period_s * 1e3 / signal("Sync", "PeriodMs").scale


def power_range(kind: str = "Meas", name: str = "Load") -> tuple[float, float]:
    """(lowest, highest) proportional power, 1/h, a power signal carries."""
    sig = signal(kind, name)
    return sig.minimum, sig.maximum


def wall_time_warning(n_ticks: int, n_nodes: int) -> str | None:
    """A warning with the estimated wall time of a long lockstep run, or None."""
    wall_s = n_ticks * n_nodes / NODE_TICKS_PER_S
    if wall_s <= WARN_WALL_S:
        return None
    return (
        f"timing: {n_ticks:,} ticks of {n_nodes} nodes: a lockstep run takes about "
        f"{_duration(wall_s)} of wall time (at about {NODE_TICKS_PER_S:,.0f} node-ticks/s); "
        "bess-hil simulate is about 5x faster"
    )


def _duration(s: float) -> str:
    if s < 2 * 3600:
        return f"{s / 60:.0f} min"
    if s < 3 * 86400:
        return f"{s / 3600:.1f} h"
    if s < 2 * 365 * 86400:
        return f"{s / 86400:.0f} days"
    return f"{s / (365.25 * 86400):.3g} years"
