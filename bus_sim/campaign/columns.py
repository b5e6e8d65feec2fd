"""The columns of a campaign table: fixed ones, the point's parameters, the metrics kept.

Order: ``point``, ``key``, the parameters (their field paths, in spec order), ``replicate``,
``seed``, the metrics (in spec order), ``verdict``, ``wall_s``, ``worker``, ``mode``,
``campaign``, ``digest``, ``versions``. Every column but ``wall_s`` and ``worker`` is the same
whichever executor ran the point.
"""

from __future__ import annotations

HEAD = ("point", "key")
AFTER_PARAMS = ("replicate", "seed")
TAIL = ("verdict", "wall_s", "worker", "mode", "campaign", "digest", "versions")
#: Columns that depend on where and how fast a point ran.
VOLATILE = ("wall_s", "worker")

#: Metric name -> (what it is, units; the modes that have it).
METRICS: dict[str, tuple[str, tuple[str, ...]]] = {
    "max_xi": ("max |xi| over both channels and the run (funnel bound: 1)", ("reference", "bus")),
    "max_xi_power": ("max |xi| of the power channel", ("reference", "bus")),
    "max_xi_soc": ("max |xi| of the SoC channel", ("reference", "bus")),
    "funnel_held": ("max |xi| < 1 in both channels (bool)", ("reference", "bus")),
    "escapes": ("funnel escapes recorded (tick, edge)", ("reference", "bus")),
    "err_power": ("max |Phat_i - P_a| once settled, 1/h", ("reference", "bus")),
    "err_soc": ("max |Ehat_i - E_a| once settled", ("reference", "bus")),
    "bound_power": (
        "Diam(G) rho_inf / 2 of the power channel (bound (10)), 1/h",
        ("reference", "bus"),
    ),
    "bound_soc": ("Diam(G) rho_inf / 2 of the SoC channel (bound (13))", ("reference", "bus")),
    "a2_first_h": ("time the first BESS reaches a2, h (nan: none)", ("reference", "bus")),
    "a2_spread_min": ("spread of the a2 times, min", ("reference", "bus")),
    "mismatch": ("max |sum P - sum D| in the supply window, 1/h", ("reference", "bus")),
    "bound_mismatch": ("n Diam(G) rho_inf / 2, 1/h", ("reference", "bus")),
    "chatter_max": ("total variation of P_i per hour, max over nodes, 1/h", ("reference", "bus")),
    "stability_period_s": (
        "longest period whose sub-step is within the loader's explicit-integration estimate, s",
        ("reference", "bus"),
    ),
    "meas_lost": ("Meas frames the simulator did not send (frame_loss)", ("bus",)),
    "rx_lost": ("frames lost at the receivers (frame_loss)", ("bus",)),
    "delay_held": ("Est frames held by the receivers (delay)", ("bus",)),
    "late_setpoints": ("Cmd frames not in their tick's slot", ("bus",)),
    "frames": ("frames on the bus", ("bus",)),
}

#: Metrics kept when a campaign lists none.
DEFAULT_METRICS = (
    "max_xi",
    "funnel_held",
    "escapes",
    "err_power",
    "err_soc",
    "bound_power",
    "bound_soc",
    "a2_spread_min",
    "mismatch",
)


def columns(params: list[str], metrics: list[str]) -> list[str]:
    """Every column of a table, in order."""
    return [*HEAD, *params, *AFTER_PARAMS, *metrics, *TAIL]


def split(names: list[str]) -> tuple[list[str], list[str]]:
    """(parameter columns, metric columns) of a table's column names."""
    fixed = set(HEAD) | set(AFTER_PARAMS) | set(TAIL)
    metrics = [c for c in names if c in METRICS]
    params = [c for c in names if c not in fixed and c not in METRICS]
    return params, metrics
