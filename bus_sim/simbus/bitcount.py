"""Bits on the wire of one CAN / CAN FD frame, table-driven (a few microseconds per frame).

Classic frames are counted exactly as :func:`bus_sim.busload.exact_frame_bits` (``canbusload
-e``): SOF .. end of CRC sequence with the real identifier, control and data bits and the
CRC-15 (polynomial 0x4599) computed over them; a stuff bit after every five equal bits (the
stuff bit starts the next run; one due right after the last CRC bit counts); plus CRC
delimiter, ACK slot, ACK delimiter, 7-bit EOF and the 3-bit interframe space. Remote frames
(RTR) carry no data field. Both the CRC and the stuffing advance one byte at a time through
precomputed tables (:data:`_CRC15` and the stuffing state machine :data:`_STUFF`), so a frame
costs about a dozen table look-ups instead of a hundred Python-level bit steps, and the
header part (SOF .. DLC) is cached per identifier and DLC.

CAN FD frames (ISO 11898-1:2015), an honest model with these simplifications:

- dynamic stuffing is counted exactly over SOF .. end of the data field (the real bits:
  identifier, RRS, IDE, FDF, res, BRS, ESI, DLC, data padded with zero bytes to the FD
  length); stuff bits that fall in SOF..BRS are arbitration-phase bits, the others data-phase;
- the stuff-count field (4 bits) and the CRC (17 bits up to 16 data bytes, 21 above) use
  fixed stuffing: one fixed stuff bit before the stuff count and one after every 4 bits, 6
  (CRC-17) or 7 (CRC-21) bits; the CRC value does not change the length, so it is not computed;
- the bit-rate switch happens at bit boundaries: BRS is the last arbitration-phase bit and
  the CRC delimiter the first nominal bit again; without BRS every bit is at the nominal rate;
- CRC delimiter, ACK, ACK delimiter, EOF and IFS are 13 nominal bits, as for classic frames.

:func:`frame_bits` returns ``(nominal_bits, data_phase_bits)``; the wire time in seconds is
``nominal_bits / bitrate + data_phase_bits / data_bitrate``. :class:`BitCache` memoises it by
the frame's content for traffic that repeats.
"""

from __future__ import annotations

from can.util import dlc2len, len2dlc

#: CRC delimiter, ACK slot, ACK delimiter (3), EOF (7), interframe space (3): recessive bits
#: after the stuffed region of every frame.
TRAILER_BITS = 13
#: Interframe space after EOF (or after an error delimiter), bits.
IFS_BITS = 3
#: Bits of an error frame after the point of destruction: 6-bit error flag, 8-bit error
#: delimiter, 3-bit interframe space.
ERROR_FRAME_BITS = 17
_CRC15_POLY = 0x4599


def _crc15_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 7
        for _ in range(8):
            crc = ((crc << 1) ^ _CRC15_POLY) if crc & 0x4000 else crc << 1
            crc &= 0x7FFF
        table.append(crc)
    return tuple(table)


def _crc15_bits(value: int, width: int, crc: int = 0) -> int:
    """CRC-15 register after ``width`` bits of ``value`` (MSB first), bit by bit."""
    for k in range(width - 1, -1, -1):
        feedback = ((value >> k) & 1) ^ (crc >> 14)
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= _CRC15_POLY
    return crc


#: CRC-15 byte table: ``crc = ((crc << 8) & 0x7FFF) ^ _CRC15[(crc >> 7) ^ byte]``.
_CRC15 = _crc15_table()
#: CRC-15 after the first 3 (standard id) or 7 (extended id) header bits, by their value.
_CRC_HEAD3 = tuple(_crc15_bits(v, 3) for v in range(8))
_CRC_HEAD7 = tuple(_crc15_bits(v, 7) for v in range(128))

# Stuffing state machine. State 0: start of frame (no run yet); state 1 + 4*b + (r-1): the
# last r (1..4) bits were b. A table entry packs (stuff bits inserted << 4) | next state.
_STATES = 9


def _stuff_step(state: int, value: int, width: int) -> int:
    bit_run = -1 if state == 0 else (state - 1) >> 2
    run = 0 if state == 0 else ((state - 1) & 3) + 1
    stuffed = 0
    for k in range(width - 1, -1, -1):
        bit = (value >> k) & 1
        if bit == bit_run:
            run += 1
        else:
            bit_run, run = bit, 1
        if run == 5:
            stuffed += 1
            bit_run, run = 1 - bit, 1  # the stuff bit starts the next run
    return (stuffed << 4) | (1 + 4 * bit_run + run - 1)


def _stuff_table(width: int) -> tuple[int, ...]:
    """Entry ``(state << width) | value`` for a chunk of ``width`` bits."""
    return tuple(_stuff_step(s, v, width) for s in range(_STATES) for v in range(1 << width))


#: Stuffing tables by chunk width (1..8 bits).
_STUFF = {w: _stuff_table(w) for w in range(1, 9)}
_ST8 = _STUFF[8]
_ST7 = _STUFF[7]
_ST3 = _STUFF[3]


def _stuff_value(state: int, value: int, width: int) -> tuple[int, int]:
    """(stuff bits, next state) after ``width`` bits of ``value``, leading partial chunk first."""
    count = 0
    head = width & 7
    if head:
        p = _STUFF[head][(state << head) | (value >> (width - head))]
        count, state = p >> 4, p & 15
    for shift in range(width - head - 8, -1, -8):
        p = _ST8[(state << 8) | ((value >> shift) & 0xFF)]
        count += p >> 4
        state = p & 15
    return count, state


#: (crc, stuff bits, stuffing state, fixed bits) after SOF..DLC, by (id, extended, remote, dlc).
_HEADS: dict[tuple[int, bool, bool, int], tuple[int, int, int, int]] = {}
_HEADS_MAX = 1 << 16


def _head(arbitration_id: int, extended: bool, remote: bool, dlc: int) -> tuple[int, int, int, int]:
    """CRC register, stuff bits and stuffing state after SOF .. DLC, and the frame's bits
    without data and stuff bits up to the end of the CRC (34 standard, 54 extended)."""
    if extended:
        head = (
            ((arbitration_id >> 18) << 27)
            | (3 << 25)  # SRR, IDE recessive
            | ((arbitration_id & 0x3FFFF) << 7)
            | (int(remote) << 6)
            | dlc
        )  # 39 bits: SOF(0) base(11) SRR IDE ext(18) RTR r1 r0 DLC(4)
        first = head >> 32
        crc = _CRC_HEAD7[first]
        p = _ST7[first]
        rest: tuple[int, ...] = (
            (head >> 24) & 0xFF,
            (head >> 16) & 0xFF,
            (head >> 8) & 0xFF,
            head & 0xFF,
        )
        fixed = 54
    else:
        head = (arbitration_id << 7) | (int(remote) << 6) | dlc  # SOF(0) id(11) RTR IDE r0 DLC
        first = head >> 16
        crc = _CRC_HEAD3[first]
        p = _ST3[first]
        rest = ((head >> 8) & 0xFF, head & 0xFF)
        fixed = 34
    count = p >> 4
    state = p & 15
    for byte in rest:
        crc = ((crc << 8) & 0x7FFF) ^ _CRC15[(crc >> 7) ^ byte]
        p = _ST8[(state << 8) | byte]
        count += p >> 4
        state = p & 15
    return crc, count, state, fixed


def classic_bits(
    arbitration_id: int, extended: bool, remote: bool, dlc: int, data: bytes | bytearray
) -> int:
    """Bits on the wire of a classic frame incl. stuff bits, EOF and IFS (``canbusload -e``).

    ``data`` is the data field (ignored for a remote frame); ``dlc`` the 4-bit DLC code.
    The header part (SOF .. DLC) is computed once per identifier and DLC.
    """
    if remote:
        data = b""
    key = (arbitration_id, extended, remote, dlc)
    found = _HEADS.get(key)
    if found is None:
        if len(_HEADS) >= _HEADS_MAX:
            _HEADS.clear()
        found = _HEADS[key] = _head(arbitration_id, extended, remote, dlc)
    crc, count, state, fixed = found
    table = _CRC15
    st8 = _ST8
    for byte in data:
        crc = ((crc << 8) & 0x7FFF) ^ table[(crc >> 7) ^ byte]
        p = st8[(state << 8) | byte]
        count += p >> 4
        state = p & 15
    p = st8[(state << 8) | (crc >> 7)]
    count += p >> 4
    p = _ST7[((p & 15) << 7) | (crc & 0x7F)]
    count += p >> 4
    return fixed + 8 * len(data) + count + TRAILER_BITS


def crc15(arbitration_id: int, extended: bool, remote: bool, dlc: int, data: bytes) -> int:
    """The CRC-15 of a classic frame, over SOF .. end of data (for tests and tools)."""
    if remote:
        data = b""
    if extended:
        head = (
            ((arbitration_id >> 18) << 27)
            | (3 << 25)
            | ((arbitration_id & 0x3FFFF) << 7)
            | (int(remote) << 6)
            | dlc
        )
        width = 39
    else:
        head = (arbitration_id << 7) | (int(remote) << 6) | dlc
        width = 19
    crc = _crc15_bits(head, width)
    for byte in data:
        crc = ((crc << 8) & 0x7FFF) ^ _CRC15[(crc >> 7) ^ byte]
    return crc


def fd_bits(
    arbitration_id: int, extended: bool, brs: bool, esi: bool, data: bytes | bytearray
) -> tuple[int, int]:
    """(arbitration-phase bits, data-phase bits) of a CAN FD frame (see the module docstring)."""
    dlc = len2dlc(len(data))
    length = dlc2len(dlc)
    if length > len(data):
        data = bytes(data) + bytes(length - len(data))
    if extended:
        head = (
            ((arbitration_id >> 18) << 24)
            | (3 << 22)  # SRR, IDE
            | ((arbitration_id & 0x3FFFF) << 4)
            | (1 << 2)  # RRS 0, FDF 1, res 0
            | int(brs)
        )
        head_bits = 36
    else:
        head = (arbitration_id << 5) | (1 << 2) | int(brs)  # SOF id RRS IDE FDF res BRS
        head_bits = 17
    arb_stuff, state = _stuff_value(0, head, head_bits)
    p = _STUFF[5][(state << 5) | (int(esi) << 4) | dlc]
    data_stuff, state = p >> 4, p & 15
    for byte in data:
        p = _ST8[(state << 8) | byte]
        data_stuff += p >> 4
        state = p & 15
    crc_bits, fixed_stuff = (17, 6) if length <= 16 else (21, 7)
    data_phase = 5 + 8 * length + data_stuff + 4 + crc_bits + fixed_stuff
    nominal = head_bits + arb_stuff + TRAILER_BITS
    if brs:
        return nominal, data_phase
    return nominal + data_phase, 0


def frame_bits(msg) -> tuple[int, int]:
    """(nominal-rate bits, data-rate bits) of a ``can.Message`` on the wire, EOF and IFS included."""
    if msg.is_fd:
        return fd_bits(
            msg.arbitration_id,
            msg.is_extended_id,
            msg.bitrate_switch,
            msg.error_state_indicator,
            msg.data,
        )
    return (
        classic_bits(
            msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.dlc, msg.data
        ),
        0,
    )


class BitCache:
    """:func:`frame_bits` memoised by the frame's content; cleared when it holds ``size`` frames."""

    __slots__ = ("_bits", "_size", "hits", "misses")

    def __init__(self, size: int = 65536) -> None:
        self._bits: dict[tuple, tuple[int, int]] = {}
        self._size = size
        self.hits = 0
        self.misses = 0

    def bits(self, msg) -> tuple[int, int]:
        data = bytes(msg.data)
        key = (
            msg.arbitration_id,
            msg.is_extended_id
            | (msg.is_remote_frame << 1)
            | (msg.is_fd << 2)
            | (msg.bitrate_switch << 3)
            | (msg.error_state_indicator << 4),
            msg.dlc,
            data,
        )
        found = self._bits.get(key)
        if found is not None:
            self.hits += 1
            return found
        self.misses += 1
        if len(self._bits) >= self._size:
            self._bits.clear()
        found = self._bits[key] = frame_bits(msg)
        return found
