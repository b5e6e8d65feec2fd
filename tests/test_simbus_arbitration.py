"""Arbitration order, collisions and transmit order on the simulated bus."""

from __future__ import annotations

import can

from bus_sim.simbus import Medium, SimBus, arbitration_key


def _std(i: int, data: bytes = b"\x00") -> can.Message:
    return can.Message(arbitration_id=i, is_extended_id=False, data=data)


def _bus(medium: Medium, **kw) -> SimBus:
    return can.Bus(interface="simbus", channel=medium.channel, medium=medium, **kw)


def test_frames_offered_in_one_slot_leave_lowest_identifier_first():
    m = Medium("arb", bitrate=500_000)
    senders = [_bus(m) for _ in range(4)]
    rx = _bus(m)
    try:
        ids = [0x300, 0x181, 0x7FF, 0x080, 0x181 + 5, 0x700, 0x010]
        for k, i in enumerate(ids):
            senders[k % 4].send(_std(i, bytes([k])))
        m.run_until(0.01)
        got = [rx.recv(0) for _ in ids]
        assert [g.arbitration_id for g in got] == sorted(ids)
        stamps = [g.timestamp for g in got]
        assert stamps == sorted(stamps)
        # back to back: each frame's EOF ends one wire time after the previous one's (the
        # wire time includes the 3-bit interframe space after EOF)
        t = 0.0
        for g in got:
            t += m.wire_time(g)
            assert abs(g.timestamp - (t - 3 / 500_000)) < 1e-12
        assert rx.recv(0) is None
    finally:
        for b in [*senders, rx]:
            b.shutdown()


def test_standard_beats_extended_and_data_beats_remote_at_equal_base_id():
    base = 0x123
    std_data = arbitration_key(base, False, False)
    std_remote = arbitration_key(base, False, True)
    ext_data = arbitration_key(base << 18, True, False)
    ext_remote = arbitration_key(base << 18, True, True)
    assert std_data < std_remote < ext_data < ext_remote
    assert arbitration_key(base - 1, False, True) < std_data
    assert arbitration_key(((base - 1) << 18) | 0x3FFFF, True, True) < std_data


def test_extended_and_remote_order_on_the_wire():
    m = Medium("arb2")
    a, b, c, rx = _bus(m), _bus(m), _bus(m), _bus(m)
    try:
        a.send(can.Message(arbitration_id=0x123 << 18, is_extended_id=True, data=b"\x01"))
        b.send(can.Message(arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=1))
        c.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01"))
        m.run_until(0.01)
        got = [rx.recv(0) for _ in range(3)]
        assert [(g.is_extended_id, g.is_remote_frame) for g in got] == [
            (False, False),
            (False, True),
            (True, False),
        ]
    finally:
        for bus in (a, b, c, rx):
            bus.shutdown()


def test_identical_frames_from_two_controllers_merge_and_count_a_collision():
    m = Medium("coll")
    a, b, rx = _bus(m), _bus(m), _bus(m)
    try:
        a.send(_std(0x181, b"\x05"))
        b.send(_std(0x181, b"\x05"))
        m.run_until(0.01)
        assert rx.recv(0).data == b"\x05"
        assert rx.recv(0) is None
        assert m.stats.collisions == 1 and m.stats.error_frames == 0
        assert a.controller.tx_frames == b.controller.tx_frames == 1
    finally:
        for bus in (a, b, rx):
            bus.shutdown()


def test_same_identifier_with_different_data_is_a_bit_error_until_one_is_passive():
    # Both controllers are error-active: the one sending the recessive bit first (data 0x06
    # against 0x05) sees a bit error, the error flag destroys the frame, both add 8 to TEC
    # and retry. After 16 rounds both have TEC 128 (error-passive); the loser's error flag
    # is then recessive, the winner's frame goes through, and the loser's follows alone.
    m = Medium("coll2")
    a, b = _bus(m), _bus(m)
    rx = _bus(m, receive_error_frames=True)
    try:
        a.send(_std(0x181, b"\x05"))
        b.send(_std(0x181, b"\x06"))
        m.run_until(0.1)
        frames = [rx.recv(0) for _ in range(18)]
        errors = [f for f in frames if f.is_error_frame]
        data = [bytes(f.data) for f in frames if not f.is_error_frame]
        assert len(errors) == 16
        assert data == [b"\x05", b"\x06"]
        assert rx.recv(0) is None
        assert m.stats.collisions == 17
        assert m.stats.error_frames == 16
        assert a.controller.tec == 16 * 8 - 1  # winner: 16 errors, 1 success
        assert b.controller.tec == 17 * 8 - 1  # loser: one more error, then its success
        assert rx.controller.rec == 16 - 2
    finally:
        for bus in (a, b, rx):
            bus.shutdown()


def test_tx_fifo_keeps_a_controllers_send_order():
    m = Medium("fifo")
    master = _bus(m, tx_fifo=True)
    rx = _bus(m)
    try:
        for i in (0x201, 0x202, 0x080):
            master.send(_std(i))
        m.run_until(0.01)
        assert [rx.recv(0).arbitration_id for _ in range(3)] == [0x201, 0x202, 0x080]
    finally:
        master.shutdown()
        rx.shutdown()


def test_without_tx_fifo_a_controller_sends_its_highest_priority_first():
    m = Medium("nofifo")
    master = _bus(m)
    rx = _bus(m)
    try:
        for i in (0x201, 0x202, 0x080):
            master.send(_std(i))
        m.run_until(0.01)
        assert [rx.recv(0).arbitration_id for _ in range(3)] == [0x080, 0x201, 0x202]
    finally:
        master.shutdown()
        rx.shutdown()
