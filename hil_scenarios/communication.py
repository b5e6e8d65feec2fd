"""The scenario's ``[communication]`` table: periodic or event-triggered Est.

    [communication]
    est = "event"        # "periodic" (default: every tick) or "event" (bms_node.trigger)
    sigma = 0.24         # trigger threshold, a share of the funnel margin sigma * rho * (1 - xi)
    max_silence = 30     # ticks: an Est at least this often

Range checks are :func:`bms_node.trigger.problems` (one line per bad field). The loader warns
when sigma is above the sufficient bound of docs/event_triggered.md
(:func:`bms_node.trigger.sigma_bound`).
"""

from __future__ import annotations

from typing import Any

from bms_node.trigger import (
    DEFAULT_MAX_SILENCE,
    DEFAULT_SIGMA,
    PERIODIC,
    Communication,
    problems,
    sigma_bound,
)

KEYS = ("est", "sigma", "max_silence")


def communication(ctx: Any, data: dict[str, Any], estimator: Any, timing: Any) -> Communication:
    """Parse ``data["communication"]`` with the loader's context ``ctx`` (one-line errors)."""
    if "communication" not in data:
        return PERIODIC
    p = "communication"
    tbl = ctx.table(data[p], p)
    ctx.check_keys(tbl, p, KEYS)
    comm = Communication(
        est=ctx.str_(tbl, "est", p, "periodic"),
        sigma=ctx.num(tbl, "sigma", p, DEFAULT_SIGMA),
        max_silence=ctx.int_(tbl, "max_silence", p, DEFAULT_MAX_SILENCE),
    )
    for field, reason in problems(comm):
        ctx.fail(f"{p}.{field}", reason)
    if comm.event and estimator.kind != "ppc":
        ctx.fail(f"{p}.est", f"event-triggered Est needs the ppc estimator (its funnel sets the "
                 f"threshold), not {estimator.kind!r}")  # fmt: skip
    if comm.event:
        lam = max(estimator.power.lam, estimator.soc.lam)
        bound = sigma_bound(lam, timing.period_h)
        if comm.sigma > bound:
            ctx.warnings.append(
                f"communication: sigma = {comm.sigma:g} is above the sufficient bound "
                f"e^(-lambda P) / 4 = {bound:.3g} (docs/event_triggered.md); expect funnel escapes"
            )
    return comm
