"""Arbitration priority of a frame (ISO 11898-1): a smaller key wins the bus.

The key packs the arbitration field as it appears on the wire, bit 0 dominant: the 11-bit
base identifier, then RTR (standard) or SRR (extended, recessive), IDE, the 18-bit identifier
extension and the extended frame's RTR. Hence, at equal base identifier, a standard data
frame beats a standard remote frame, which beats any extended frame; among extended frames
the data frame beats the remote frame. CAN FD frames have a dominant RRS bit in the RTR
position and arbitrate like data frames.
"""

from __future__ import annotations


def arbitration_key(arbitration_id: int, extended: bool, remote: bool = False) -> int:
    """Comparable priority of a frame; lower transmits first."""
    if extended:
        return (
            ((arbitration_id >> 18) << 21)
            | (3 << 19)  # SRR, IDE recessive
            | ((arbitration_id & 0x3FFFF) << 1)
            | int(remote)
        )
    return (arbitration_id << 21) | (int(remote) << 20)


def accepts(filters, arbitration_id: int, extended: bool) -> bool:
    """python-can acceptance-filter semantics (:meth:`can.BusABC.set_filters`)."""
    if not filters:
        return True
    for f in filters:
        if "extended" in f and f["extended"] != extended:
            continue
        if (f["can_id"] ^ arbitration_id) & f["can_mask"] == 0:
            return True
    return False
