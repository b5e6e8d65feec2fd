"""Acceptance filters of the simulated bus decide at transmission who receives a frame."""

from __future__ import annotations

import can
import pytest

from bus_sim.simbus import Medium, SimBus


def _std(i: int) -> can.Message:
    return can.Message(arbitration_id=i, is_extended_id=False, data=b"\x01\x02")


def _bus(medium: Medium, **kw) -> SimBus:
    return can.Bus(interface="simbus", channel=medium.channel, medium=medium, **kw)


def _only(*ids: int) -> list[dict]:
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]


def test_a_bus_gets_only_what_it_listens_to():
    m = Medium("filt")
    tx = _bus(m)
    node1 = _bus(m, can_filters=_only(0x80, 0x201, 0x182, 0x184))  # Sync, own Meas, neighbours
    node2 = _bus(m, can_filters=_only(0x80, 0x202, 0x181, 0x183))
    est_all = _bus(m, can_filters=[{"can_id": 0x180, "can_mask": 0x780}])  # every Est
    everything = _bus(m)
    try:
        ids = [0x80, 0x181, 0x182, 0x183, 0x184, 0x201, 0x202, 0x701]
        for i in ids:
            tx.send(_std(i))
        m.run_until(0.1)

        def drain(bus):
            out = []
            while (msg := bus.recv(0)) is not None:
                out.append(msg.arbitration_id)
            return out

        assert drain(node1) == [0x80, 0x182, 0x184, 0x201]
        assert drain(node2) == [0x80, 0x181, 0x183, 0x202]
        assert drain(est_all) == [0x181, 0x182, 0x183, 0x184]
        assert drain(everything) == ids
        # filtered in the controller: nothing else was ever queued or counted for node1
        assert node1.controller.rx_frames == 4
        assert tx.controller.rx_frames == 0  # no own messages
    finally:
        for b in (tx, node1, node2, est_all, everything):
            b.shutdown()


def test_filters_apply_at_transmission_not_at_send_or_recv():
    m = Medium("filt2")
    tx, rx = _bus(m), _bus(m, can_filters=_only(0x100))
    try:
        tx.send(_std(0x200))  # offered while rx does not listen to it
        rx.set_filters(_only(0x200))  # the controller's filter changes before transmission
        m.run_until(0.01)
        msg = rx.recv(0)
        assert msg is not None and msg.arbitration_id == 0x200
        m.run_until(0.02)
        rx.set_filters(_only(0x100))  # a frame already delivered stays delivered
        tx.send(_std(0x200))
        m.run_until(0.03)
        assert rx.recv(0) is None
        assert rx.controller.rx_frames == 1
    finally:
        tx.shutdown()
        rx.shutdown()


def test_extended_flag_in_a_filter():
    m = Medium("filt3")
    tx = _bus(m)
    rx = _bus(m, can_filters=[{"can_id": 0x181, "can_mask": 0x1FFFFFFF, "extended": True}])
    try:
        tx.send(_std(0x181))
        tx.send(can.Message(arbitration_id=0x181, is_extended_id=True, data=b"\x01"))
        m.run_until(0.01)
        msg = rx.recv(0)
        assert msg.is_extended_id and rx.recv(0) is None
    finally:
        tx.shutdown()
        rx.shutdown()


def test_receivers_share_one_message_object_and_the_sender_keeps_its_own():
    m = Medium("share")
    tx, a, b = _bus(m), _bus(m), _bus(m)
    try:
        sent = _std(0x181)
        tx.send(sent)
        sent.data[0] = 0xFF  # the caller reuses its message after send(): the frame is a copy
        m.run_until(0.01)
        ra, rb = a.recv(0), b.recv(0)
        assert ra is rb
        assert ra.data == b"\x01\x02" and ra.is_rx and ra.channel == "share"
    finally:
        for bus in (tx, a, b):
            bus.shutdown()


def test_own_messages_come_back_when_they_leave_the_wire():
    m = Medium("own")
    tx, rx = _bus(m, receive_own_messages=True), _bus(m)
    try:
        tx.send(_std(0x181))
        assert tx.recv(0) is None  # lockstep: not on the wire yet
        m.run_until(0.01)
        echo, other = tx.recv(0), rx.recv(0)
        assert echo is not other and not echo.is_rx and other.is_rx
        assert echo.timestamp == other.timestamp == pytest.approx(m.wire_time(other) - 3 / 500_000)
    finally:
        tx.shutdown()
        rx.shutdown()


def test_exact_and_wide_filters_together_deliver_in_attach_order():
    # exact filters go through the identifier index, wide ones through the filter check;
    # the delivery order is still the order the buses were opened
    m = Medium("mixed")
    tx = _bus(m)
    order = []
    exact = _bus(m, can_filters=_only(0x181))
    wide = _bus(m, can_filters=[{"can_id": 0x180, "can_mask": 0x780}])
    both = _bus(m, can_filters=[{"can_id": 0x181, "can_mask": 0x1FFFFFFF}])  # std and ext
    catch_all = _bus(m)
    for name, bus in (("exact", exact), ("wide", wide), ("both", both), ("all", catch_all)):
        bus.set_listener(lambda msg, name=name: order.append((name, msg.is_extended_id)))
    try:
        tx.send(_std(0x181))
        tx.send(can.Message(arbitration_id=0x181, is_extended_id=True, data=b""))
        tx.send(_std(0x182))
        m.run_until(0.01)
        # extended 0x181 has base identifier 0 and goes first; the unflagged filters take it
        # (0x780 of the wide one only looks at the low 11 bits)
        assert order == [
            ("wide", True),
            ("both", True),
            ("all", True),
            ("exact", False),
            ("wide", False),
            ("both", False),
            ("all", False),
            ("wide", False),  # 0x182
            ("all", False),
        ]
    finally:
        for b in (tx, exact, wide, both, catch_all):
            b.shutdown()
