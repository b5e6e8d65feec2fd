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
SECURITY_KEYS = ("profile", "seed")
#: The attack fault kinds (bus_sim/attacks.py); they need a profile other than "off" to be
#: told from genuine frames, but run with security off too (the attack table's "off" rows).
ATTACK_KINDS = ("forge", "replay", "compromised")


@dataclass(frozen=True)
class SecuritySpec:
    profile: str = "off"
    seed: int = 0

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
    return SecuritySpec(profile=profile, seed=seed)
