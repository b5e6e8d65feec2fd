"""End-to-end protection of node frames, in the manner of AUTOSAR E2E profiles 1 and 2.

Every Est, Meas, Cmd and Diag frame (the kinds with ``e2e=True`` in :mod:`dbc.layout`; not the
Sync, and not the Heartbeat, which is the 1-byte CiA 301 one with the NMT state only) carries

- ``Crc`` in byte 0: CRC-8 SAE J1850 (polynomial 0x1D, initial value 0xFF, final XOR 0xFF,
  not reflected; check value of ``b"123456789"`` is 0x4B) computed over the 16-bit *data ID*
  followed by payload bytes 1..7 (every byte except the CRC byte itself);
- ``AliveCounter`` in the low nibble of byte 1: 0..15, wrapping.

The alive counter has one rule in every profile and mode: it numbers the sender's
*transmission slots* of that message, mod 16. A message sent every tick (Meas, Cmd, periodic
Est) has one slot per tick, so its counter is the tick mod 16 (a slot the sender missed, e.g.
while it booted, shows as a step, as a lost frame would); Diag has one per heartbeat period,
so ``tick // heartbeat_ticks``; an event-triggered Est (:mod:`bms_node.trigger`) has one per
frame sent, so its counter is the number of Est frames its node sent before it and silent ticks
do not advance it. A receiver (:class:`dbc.codec.FrameChecker`) drops a repeated counter,
accepts steps of 1..3 (up to two lost frames) and drops a larger step as stale,
resynchronising on it; freshness in time is the Heartbeat's (docs/event_triggered.md section
4). With SecOC (docs/secoc.md section 2) the ``fd`` layout carries the counter, authenticated;
``classic`` has no room for it in Est, Meas and Cmd, and the receiving endpoint
(:mod:`dbc.secoc.endpoint`) rebuilds it by this rule: the tick of the frame's freshness
value, or, for an event-triggered Est, the count of that sender's frames it authenticated.

The data ID is the frame's actual identifier (function code + node-ID) as two bytes,
little-endian. It is not transmitted; a receiver that files a frame under the wrong
identifier (a mis-routed, spoofed or corrupted id) therefore sees a CRC mismatch.

Pure Python and table driven: the 256-entry table is built once at import.
"""

from __future__ import annotations

from collections.abc import Iterable

CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOR_OUT = 0xFF


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


#: CRC-8 SAE J1850 table: ``TABLE[crc ^ byte]`` is the register after shifting in ``byte``.
CRC8_TABLE: tuple[int, ...] = _make_table(CRC8_POLY)


def crc8_update(register: int, data: Iterable[int]) -> int:
    """Shift ``data`` into the (un-finalised) CRC register and return the new register."""
    table = CRC8_TABLE
    for byte in data:
        register = table[register ^ byte]
    return register


def crc8(data: Iterable[int]) -> int:
    """CRC-8 SAE J1850 of ``data`` (init 0xFF, xor-out 0xFF)."""
    return crc8_update(CRC8_INIT, data) ^ CRC8_XOR_OUT


def data_id_register(data_id: int) -> int:
    """CRC register after the 16-bit data ID (little-endian); precompute it once per frame id."""
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"data ID 0x{data_id:X} does not fit 16 bits")
    return crc8_update(CRC8_INIT, (data_id & 0xFF, data_id >> 8))


def e2e_crc(data_id: int, payload: bytes | bytearray) -> int:
    """CRC of a frame: data ID (2 bytes little-endian) then ``payload[1:]`` (byte 0 is the CRC)."""
    return crc8_update(data_id_register(data_id), payload[1:]) ^ CRC8_XOR_OUT
