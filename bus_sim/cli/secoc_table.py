"""``bess-hil dbc --profile classic|fd``: the secured layout of a SecOC profile as a table."""

from __future__ import annotations

from dbc import secoc_layout


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else f"{x:g}"


def profile_table(profile: str) -> str:
    """Every message of ``profile``: length, frame format, MAC width, signals by bit, and what
    the layout gives up against the plain one (dbc/secoc_layout.py)."""
    dbc = secoc_layout.DBC_NAMES[profile]
    lines = [
        f"SecOC profile {profile} (dbc/{dbc}): {secoc_layout.network_comment(profile)}",
        "",
        f"{'kind':<10} {'DLC':>3} {'format':<8} {'MAC':>4}  given up (classic) / note",
    ]
    for kind, sec in secoc_layout.secured(profile).items():
        fmt = "CAN FD" if sec.fd else "classic"
        mac = f"{sec.mac_bits}" if sec.secured else "-"
        note = secoc_layout.GIVEN_UP.get(kind, "") if profile == "classic" else ""
        if not sec.secured:
            note = note or "not authenticated (CiA 301 heartbeat, DLC 1)"
        elif profile == "fd":
            note = "nothing: plain signals at their bits, full 128-bit MAC"
        lines.append(f"{kind:<10} {sec.message.length:>3} {fmt:<8} {mac:>4}  {note}")
    for kind, sec in secoc_layout.secured(profile).items():
        lines += [
            "",
            f"{kind}:",
            f"    {'bits':<9} {'signal':<15} {'scale':>7} {'offset':>9}  range",
        ]
        for s in sorted(sec.message.signals, key=lambda s: s.start):
            bits = f"{s.start}..{s.start + s.length - 1}"
            rng = f"[{_num(s.minimum)}, {_num(s.maximum)}] {s.unit}".rstrip()
            lines.append(
                f"    {bits:<9} {s.name:<15} {_num(s.scale):>7} {_num(s.offset):>9}  {rng}"
            )
    return "\n".join(lines)
