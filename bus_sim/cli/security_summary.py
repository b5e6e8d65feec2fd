"""The SecOC lines of a run's summary: profile, attack frames, forged accepted, drops by reason."""

from __future__ import annotations


def security_lines(sec: dict | None) -> list[str]:
    """Lines for :attr:`bus_sim.core.result.BusRunResult.security` (none without security)."""
    if not sec:
        return []
    sent = sec["attack_frames_total"]
    kinds = ", ".join(f"{k} {v}" for k, v in sorted(sec["attack_frames"].items())) or "none"
    reasons = ("bad_mac", "stale_freshness", "wrong_length")
    drops = ", ".join(f"{r} {sec['drops'].get(r, 0)}" for r in reasons)
    others = {k: v for k, v in sec["drops"].items() if k not in reasons}
    if others:
        drops += ", " + ", ".join(f"{k} {v}" for k, v in others.items())
    lines = [f"security: profile {sec['profile']}; attack frames sent {sent} ({kinds})"]
    if sec["profile"] == "off":
        lines.append(f"forged frames that crossed the bus unchecked: {sec['forged_accepted']}")
    else:
        lines.append(
            f"forged frames accepted: {sec['forged_accepted']}; dropped by the SecOC check "
            f"({sec['frames_checked']} frames checked): {drops}"
        )
        if sec["forgery_bound"] is not None:
            lines.append(
                f"forgery bound N * 2^-m: {sec['forgery_bound']:.2e} (N = forged and spoofed "
                f"frames x receivers, m = {sec['min_mac_bits']} MAC bits)"
            )
    if sec.get("unreported_nodes"):
        ids = ", ".join(map(str, sec["unreported_nodes"]))
        lines.append(
            f"node-side SecOC counts: n/a for node(s) {ids} (no report reached the simulator: "
            "nodes started elsewhere; the counts above are the simulator's own checks)"
        )
    if sec.get("compromised_lies"):
        lines.append(
            f"compromised node: {sec['compromised_lies']} Est frames with a valid MAC and a lie"
        )
    return lines
