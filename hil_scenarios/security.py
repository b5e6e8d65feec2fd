"""The ``[security]`` table of a scenario: the SecOC profile of the run (docs/secoc.md).

    [security]
    profile = "classic"   # "off" (default), "classic" (8-byte CAN) or "fd" (CAN FD)
    seed = 0              # seed of the simulation keys when no --key-file is given

Keys never come from the scenario: a run takes them from ``bess-hil run --key-file PATH``,
or derives simulation-only keys from ``seed`` (recorded in the log).
"""

from __future__ import annotations

from dataclasses import dataclass

PROFILES = ("off", "classic", "fd")
SECURITY_KEYS = ("profile", "seed", "resilient_f")
# The attack fault kinds (forge, replay, compromised) are rows of the one fault table
# (hil_scenarios/faults.py, ``attack=True``); they need a profile other than "off" to be told
# from genuine frames, but run with security off too (the attack table's "off" rows).


@dataclass(frozen=True)
class SecuritySpec:
    profile: str = "off"
    seed: int = 0
    resilient_f: int = 0  # W-MSR-style trimming of F neighbour values per side (bms_node/wmsr.py)

    @property
    def on(self) -> bool:
        return self.profile != "off"


def parse_security(ctx, table: dict) -> SecuritySpec:
    """The checked ``[security]`` table (``ctx``: the loader's context, for one-line errors)."""
    ctx.check_keys(table, "security", SECURITY_KEYS)
    profile = ctx.choice(
        ctx.str_(table, "profile", "security", "off"), PROFILES, "security.profile", "profile"
    )
    seed = ctx.int_(table, "seed", "security", 0)
    if not 0 <= seed < 2**63:
        ctx.fail("security.seed", f"seed = {seed} is outside [0, 2^63)")
    f = ctx.int_(table, "resilient_f", "security", 0)
    if not 0 <= f <= 3:
        ctx.fail("security.resilient_f", f"resilient_f = {f} is outside [0, 3]")
    return SecuritySpec(profile=profile, seed=seed, resilient_f=f)


def check_resilience(ctx, spec: SecuritySpec, ids, edges) -> None:
    """F > 0 needs a (2F + 1)-robust graph (checked exactly up to 10 nodes, else by a stated
    sufficient condition): a one-line error naming the field when it fails."""
    from bms_node.graph import robust_enough

    f = spec.resilient_f
    if f <= 0:
        return
    r = 2 * f + 1
    ok, how = robust_enough(ids, edges, r)
    if not ok:
        ctx.fail(
            "security.resilient_f",
            f"resilient_f = {f} needs a {r}-robust graph; this graph of {len(ids)} nodes is "
            f"not ({how}; F = 1 needs at least 5 nodes, e.g. a complete graph)",
        )
