"""Lockstep slots on the simulated bus: wire budget, late frames, load, listeners, isolation."""

from __future__ import annotations

import can
import pytest

from bus_sim.simbus import Medium, MediumError, SimBus, SimBusOverloadWarning


def _std(i: int, data: bytes = bytes(8)) -> can.Message:
    return can.Message(arbitration_id=i, is_extended_id=False, data=data)


def _bus(medium: Medium, **kw) -> SimBus:
    return can.Bus(interface="simbus", channel=medium.channel, medium=medium, **kw)


def test_frames_beyond_the_budget_arrive_late_in_priority_order():
    m = Medium("over", bitrate=500_000)
    tx, rx = _bus(m), _bus(m)
    try:
        ids = [0x10, 0x11, 0x12, 0x13, 0x14]
        for i in reversed(ids):
            tx.send(_std(i))
        d = [m.wire_time(_std(i)) for i in ids]  # about 250 us each at 500 kbit/s
        assert all(200e-6 < x < 300e-6 for x in d)
        slot = 1e-3
        with pytest.warns(SimBusOverloadWarning, match="overloaded"):
            s1 = m.run_until(slot)
        # three frames fit, the fourth starts before 1 ms but ends after it (in flight),
        # the fifth has not started
        first = [rx.recv(0) for _ in range(3)]
        assert [f.arbitration_id for f in first] == ids[:3]
        assert rx.recv(0) is None
        assert s1.frames == 3 and s1.backlog == 2 and s1.late == 0
        assert s1.busy_s == pytest.approx(slot)  # busy to the end of the slot
        assert s1.load == pytest.approx(1.0)
        assert s1.overloaded

        # slot 2: a new, higher-priority frame beats the pending 0x14 but not the frame in flight
        tx.send(_std(0x05))
        s2 = m.run_until(2 * slot)
        got = [rx.recv(0) for _ in range(3)]
        assert [f.arbitration_id for f in got] == [0x13, 0x05, 0x14]
        end13 = sum(d[:4])
        end05 = end13 + m.wire_time(_std(0x05))
        end14 = end05 + d[4]
        ifs = 3 / 500_000  # timestamps at the end of EOF, before the interframe space
        assert [f.timestamp for f in got] == pytest.approx(
            [end13 - ifs, end05 - ifs, end14 - ifs], abs=1e-12
        )
        assert s2.frames == 3 and s2.late == 2 and s2.backlog == 0
        assert s2.busy_s == pytest.approx(end14 - slot)
        st = m.stats
        assert st.late_frames == 2
        assert st.max_lateness_s == pytest.approx(end14 - ifs - slot)
        assert [(x.arbitration_id, x.lateness_s) for x in st.late_log] == [
            (0x13, pytest.approx(end13 - ifs - slot)),
            (0x14, pytest.approx(end14 - ifs - slot)),
        ]
        assert st.load_worst == pytest.approx(1.0)
        assert st.load_mean == pytest.approx((1.0 + (end14 - slot) / slot) / 2)
        assert st.overloaded and st.overloaded_slots == 1
        assert "overloaded" in st.summary()
    finally:
        tx.shutdown()
        rx.shutdown()


def test_a_slot_that_fits_reports_its_load_and_no_late_frame():
    m = Medium("fits", bitrate=1_000_000)
    tx, rx = _bus(m), _bus(m)
    try:
        for i in range(0x181, 0x181 + 10):
            tx.send(_std(i, bytes([i & 0xFF] * 8)))
        s = m.run_until(0.1)
        busy = sum(m.wire_time(_std(i, bytes([i & 0xFF] * 8))) for i in range(0x181, 0x18B))
        assert s.busy_s == pytest.approx(busy)
        assert s.load == pytest.approx(busy / 0.1)
        assert s.backlog == 0 and not m.stats.overloaded
        assert m.stats.bits == round(busy * 1_000_000)
        assert m.now == 0.1
    finally:
        tx.shutdown()
        rx.shutdown()


def test_listener_replies_join_the_same_slot_in_arbitration_order():
    m = Medium("listen", bitrate=500_000)
    master = _bus(m)
    log = _bus(m)
    nodes = []
    try:
        sync_only = [{"can_id": 0x80, "can_mask": 0x7FF}]
        for n in (3, 1, 2):
            node = _bus(m, can_filters=sync_only)
            node.set_listener(lambda msg, n=n, node=node: node.send(_std(0x180 + n, bytes([n]))))
            nodes.append(node)
        master.send(_std(0x80, b"\x01"))
        m.run_until(0.01)
        got = [log.recv(0) for _ in range(4)]
        assert [g.arbitration_id for g in got] == [0x80, 0x181, 0x182, 0x183]
        t = 0.0
        for g in got:
            t += m.wire_time(g)
            assert g.timestamp == pytest.approx(t - 3 / 500_000, abs=1e-12)
        assert m.stats.late_frames == 0
    finally:
        for b in [master, log, *nodes]:
            b.shutdown()


def test_two_private_media_with_the_same_channel_name_do_not_see_each_other():
    m1, m2 = Medium("bess0"), Medium("bess0")
    a1, b1 = _bus(m1), _bus(m1)
    a2, b2 = _bus(m2), _bus(m2)
    shared = can.Bus(interface="simbus", channel="bess0")
    try:
        a1.send(_std(0x181, b"\x01"))
        a2.send(_std(0x182, b"\x02"))
        m1.run_until(0.01)
        m2.run_until(0.01)
        assert b1.recv(0).arbitration_id == 0x181 and b1.recv(0) is None
        assert b2.recv(0).arbitration_id == 0x182 and b2.recv(0) is None
        assert shared.recv(0) is None
        assert m1.stats.frames == m2.stats.frames == 1
    finally:
        for b in (a1, b1, a2, b2, shared):
            b.shutdown()


def test_time_must_not_go_back_and_a_bus_must_match_its_medium():
    m = Medium("t")
    m.run_until(1.0)
    with pytest.raises(MediumError, match="go back"):
        m.run_until(0.5)
    with pytest.raises(can.CanInitializationError, match="bitrate"):
        can.Bus(interface="simbus", channel="t", medium=m, bitrate=250_000)
    with pytest.raises(can.CanInitializationError, match="channel"):
        can.Bus(interface="simbus", channel="other", medium=m)
    with pytest.raises(MediumError, match="clock"):
        Medium("t", clock="tick")


def test_two_channels_keep_their_own_stats():
    plant, inter = Medium("plant", bitrate=125_000), Medium("inter", bitrate=500_000)
    p, i = _bus(plant), _bus(inter)
    try:
        p.send(_std(0x201))
        i.send(_std(0x181))
        i.send(_std(0x182))
        plant.run_until(0.1)
        inter.run_until(0.1)
        assert (plant.stats.frames, inter.stats.frames) == (1, 2)
        assert plant.stats.slots[0].load == pytest.approx(plant.wire_time(_std(0x201)) / 0.1)
        both = inter.wire_time(_std(0x181)) + inter.wire_time(_std(0x182))
        assert inter.stats.slots[0].load == pytest.approx(both / 0.1)
    finally:
        p.shutdown()
        i.shutdown()


def test_can_fd_frames_take_their_two_phase_wire_time():
    m = Medium("fd", bitrate=500_000, data_bitrate=2_000_000)
    tx = _bus(m, fd=True)
    rx = _bus(m, fd=True)
    try:
        assert tx.protocol is can.CanProtocol.CAN_FD
        msg = can.Message(
            arbitration_id=0x181,
            is_extended_id=False,
            is_fd=True,
            bitrate_switch=True,
            data=bytes(range(48)),
        )
        tx.send(msg)
        tx.send(_std(0x182))
        m.run_until(0.01)
        fd, classic = rx.recv(0), rx.recv(0)
        assert fd.is_fd and fd.bitrate_switch and bytes(fd.data) == bytes(range(48))
        from bus_sim.simbus import fd_bits

        nominal, data = fd_bits(0x181, False, True, False, bytes(range(48)))
        ifs = 3 / 500_000
        assert fd.timestamp == pytest.approx(nominal / 500_000 + data / 2_000_000 - ifs, abs=1e-12)
        assert classic.timestamp == pytest.approx(fd.timestamp + m.wire_time(classic), abs=1e-12)
        assert m.stats.bits == nominal + data + round(m.wire_time(classic) * 500_000)
    finally:
        tx.shutdown()
        rx.shutdown()


def test_run_until_inside_a_delivery_is_refused():
    m = Medium("nested")
    tx, rx = _bus(m), _bus(m)
    caught = []

    def listener(msg):
        try:
            m.run_until(1.0)
        except MediumError as exc:
            caught.append(str(exc))

    rx.set_listener(listener)
    try:
        tx.send(_std(0x10))
        m.run_until(0.01)
        assert caught and "inside a delivery" in caught[0]
    finally:
        tx.shutdown()
        rx.shutdown()
