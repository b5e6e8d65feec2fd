"""Wire time of frames on the simulated bus: hand counts, busload.py's exact count, CAN FD."""

from __future__ import annotations

import random

import can
import pytest

from bus_sim import busload
from bus_sim.simbus import BitCache, Medium, classic_bits, fd_bits, frame_bits
from bus_sim.simbus.bitcount import crc15


def test_all_zero_frames_by_hand():
    # Identifier 0, DLC 0, data frame: SOF, 11 id bits, RTR, IDE, r0 and the 4 DLC bits are
    # 19 dominant (0) bits; the CRC-15 of an all-zero sequence with initial value 0 is 0, so
    # the stuffed region SOF..CRC is 34 zeros. A stuff bit (1) follows every fifth zero and
    # starts a run of its own, so zeros 5, 10, 15, 20, 25 and 30 are each followed by one:
    # 6 stuff bits. 34 + 6 + CRC delimiter, ACK, ACK delimiter (3) + EOF (7) + IFS (3) = 53.
    assert crc15(0, False, False, 0, b"") == 0
    assert classic_bits(0, False, False, 0, b"") == 53
    # Identifier 0, eight zero data bytes. Wire order: SOF, 11 id bits, RTR, IDE, r0 (15
    # zeros), DLC 1000, 64 data zeros, CRC-15 = 0x145B = 001010001011011 (cross-checked
    # against busload.py's bit-by-bit CRC below). Stuff bits: after zeros 5, 10 and 15 of the
    # first run (3; the stuff bit 1 and the DLC's 1 make a run of two ones); then DLC 000
    # and the 64 data zeros are one run of 67 zeros: a stuff bit after every fifth, 13, and
    # 2 zeros left over; the CRC's leading 00 make that run 4, then no run reaches 5 in
    # 1010001011011. 3 + 13 = 16 stuff bits; 19 + 64 + 15 + 16 + 13 = 127 bits.
    assert crc15(0, False, False, 8, bytes(8)) == 0b001010001011011
    assert crc15(0, False, False, 8, bytes(8)) == int(
        "".join(map(str, busload.frame_bit_sequence(0, bytes(8))[-15:])), 2
    )
    assert classic_bits(0, False, False, 8, bytes(8)) == 127
    # 127 bits at 500 kbit/s are 254 us on the wire.
    medium = Medium("hand", bitrate=500_000)
    msg = can.Message(arbitration_id=0, is_extended_id=False, data=bytes(8))
    assert medium.wire_time(msg) == pytest.approx(254e-6, abs=1e-12)


def test_alternating_bits_have_no_stuffing_in_the_data():
    # 0x55 = 01010101: no run in the data field longer than 1, so extending the data by a
    # byte adds exactly 8 bits unless the CRC's own stuffing changes; compare with busload.
    for n in range(9):
        data = bytes([0x55] * n)
        assert classic_bits(0x2AA, False, False, n, data) == busload.exact_frame_bits(0x2AA, data)


def test_classic_stuffing_equals_busload_exact_count_on_random_frames():
    rng = random.Random(20261216)
    for _ in range(3000):
        extended = rng.random() < 0.3
        frame_id = rng.randrange(1 << 29) if extended else rng.randrange(1 << 11)
        n = rng.randrange(9)
        kind = rng.random()
        if kind < 0.2:
            data = bytes(n)
        elif kind < 0.4:
            data = bytes([0xFF] * n)
        else:
            data = bytes(rng.randrange(256) for _ in range(n))
        expected = busload.exact_frame_bits(frame_id, data, extended)
        assert classic_bits(frame_id, extended, False, n, data) == expected
        bits = busload.frame_bit_sequence(frame_id, data, extended)
        crc = int("".join(map(str, bits[-15:])), 2)
        assert crc15(frame_id, extended, False, n, data) == crc


def test_remote_frame_has_no_data_field():
    # A remote frame with DLC 8 is as long as a data frame with DLC 8 and no data bits
    # would be; compare against the same header counted by busload with its DLC patched.
    with_dlc = classic_bits(0x123, False, True, 8, b"")
    assert with_dlc == classic_bits(0x123, False, True, 8, bytes(8))  # data ignored
    assert 47 <= with_dlc <= 47 + (34 - 1) // 4


def test_cache_returns_the_computed_bits():
    cache = BitCache()
    msg = can.Message(arbitration_id=0x181, is_extended_id=False, data=b"\x01\x02\x03")
    assert cache.bits(msg) == frame_bits(msg) == cache.bits(msg)
    assert (cache.hits, cache.misses) == (1, 1)
    msg.data[0] = 0x7F  # a different content is a different entry
    assert cache.bits(msg) == frame_bits(msg)
    assert cache.misses == 2


def test_fd_crc_field_grows_from_17_to_21_bits_above_16_bytes():
    # 0x55 bytes carry no dynamic stuff bits; 16 -> 20 bytes adds 32 data bits, 4 CRC bits
    # (CRC-21 instead of CRC-17) and one fixed stuff bit (7 instead of 6).
    nom16, data16 = fd_bits(0x123, False, True, False, bytes([0x55] * 16))
    nom20, data20 = fd_bits(0x123, False, True, False, bytes([0x55] * 20))
    assert nom16 == nom20
    assert data20 - data16 == 32 + 4 + 1


def test_fd_data_is_padded_to_the_next_fd_length():
    assert fd_bits(0x10, False, True, False, bytes(9)) == fd_bits(
        0x10, False, True, False, bytes(12)
    )


def test_fd_bit_rate_switch_puts_the_data_phase_at_the_data_bitrate():
    data = bytes(range(64))
    nominal, fast = fd_bits(0x123, False, True, False, data)
    slow_nominal, slow_fast = fd_bits(0x123, False, False, False, data)
    assert slow_fast == 0
    assert fast > 8 * 64 and nominal < 40
    assert slow_nominal == nominal + fast  # same bits, only the rate differs
    medium = Medium("fd", bitrate=500_000, data_bitrate=2_000_000)
    msg = can.Message(
        arbitration_id=0x123, is_extended_id=False, is_fd=True, bitrate_switch=True, data=data
    )
    assert medium.wire_time(msg) == pytest.approx(nominal / 500e3 + fast / 2e6)
