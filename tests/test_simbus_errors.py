"""CAN error handling on the simulated bus: error frames, retransmission, error-passive, bus-off."""

from __future__ import annotations

import json

import can
import pytest

from bus_sim.simbus import ErrorState, Medium, SimBus, WireFaultError
from bus_sim.simbus.controller import RECOVERY_SEQUENCES


def _std(i: int, data: bytes = bytes(8)) -> can.Message:
    return can.Message(arbitration_id=i, is_extended_id=False, data=data)


def _bus(medium: Medium, **kw) -> SimBus:
    return can.Bus(interface="simbus", channel=medium.channel, medium=medium, **kw)


def test_a_destroyed_frame_is_answered_by_an_error_frame_and_retransmitted():
    m = Medium("err", bitrate=500_000)
    tx = _bus(m, name="sender")
    rx = _bus(m, receive_error_frames=True)
    other = _bus(m, can_filters=[{"can_id": 0x7FF, "can_mask": 0x7FF}])
    try:
        fault = m.corrupt(lambda msg: msg.arbitration_id == 0x181, times=1)
        tx.send(_std(0x181))
        m.run_until(0.01)
        err, frame = rx.recv(0), rx.recv(0)
        assert err.is_error_frame and err.arbitration_id == 0x181
        assert not frame.is_error_frame and frame.arbitration_id == 0x181
        assert rx.recv(0) is None and other.recv(0) is None
        # the error frame replaces EOF + IFS (10 bits) by flag, delimiter and IFS (17 bits);
        # timestamps are taken at the end of the error delimiter / EOF, before the 3-bit IFS
        bits = round(m.wire_time(frame) * 500_000)
        assert err.timestamp == pytest.approx((bits - 10 + 17 - 3) / 500_000)
        assert frame.timestamp == pytest.approx((2 * bits + 7 - 3) / 500_000)
        assert fault.hits == 1
        st = m.stats
        assert (st.error_frames, st.retransmissions, st.frames) == (1, 1, 1)
        assert tx.controller.tec == 8 - 1  # +8 for the error, -1 for the success
        assert tx.controller.tx_errors == 1
        # every other controller received the error (REC +1) and then the frame (REC -1),
        # whatever its filters
        assert rx.controller.rec == other.controller.rec == 0
        assert rx.controller.rx_errors == other.controller.rx_errors == 1
        d = json.loads(json.dumps(st.to_dict()))
        assert (d["error_frames"], d["retransmissions"], d["frames"]) == (1, 1, 1)
        assert d["controllers"]["sender"] == {
            "state": "error-active",
            "tec": 7,
            "rec": 0,
            "tx_frames": 1,
            "rx_frames": 0,
            "tx_errors": 1,
            "rx_errors": 0,
            "bus_off_count": 0,
            "dropped": 0,
        }
    finally:
        for b in (tx, rx, other):
            b.shutdown()


def test_transmit_errors_make_a_controller_error_passive_then_bus_off():
    m = Medium("off", bitrate=500_000)
    tx = _bus(m, auto_recover=False)
    rx = _bus(m, receive_error_frames=True)
    seen = []
    rx.set_listener(lambda msg: seen.append((msg.is_error_frame, tx.controller.tec, tx.state)))
    try:
        m.corrupt(lambda msg: msg.arbitration_id == 0x181)  # every attempt of this frame
        tx.send(_std(0x181))
        m.run_until(0.1)
        errors = [s for s in seen if s[0]]
        assert len(errors) == 32
        assert [tec for _, tec, _ in errors] == [8 * k for k in range(1, 33)]
        assert all(state is can.BusState.ACTIVE for _, tec, state in errors if tec <= 127)
        assert all(state is can.BusState.PASSIVE for _, tec, state in errors if 127 < tec <= 255)
        assert tx.error_state is ErrorState.BUS_OFF and tx.state is can.BusState.ERROR
        assert m.stats.retransmissions == 31 and m.stats.frames == 0
        assert tx.controller.bus_off_count == 1 and tx.controller.dropped == 1
        assert m.pending == 0
        # a bus-off controller takes no part: its sends are dropped
        tx.send(_std(0x100))
        assert tx.controller.dropped == 2 and m.pending == 0
    finally:
        tx.shutdown()
        rx.shutdown()


def test_bus_off_recovers_after_128_times_11_recessive_bits():
    m = Medium("recover", bitrate=500_000)
    tx, rx = _bus(m), _bus(m)
    try:
        m.corrupt(lambda msg: True, times=32)
        tx.send(_std(0x181))
        m.run_until(0.01)
        assert tx.error_state is ErrorState.BUS_OFF
        # the remaining idle time of that 10 ms slot is far more than 128 x 11 bits (2.8 ms)
        assert RECOVERY_SEQUENCES * 11 / 500_000 < 0.005
        m.run_until(0.02)
        assert tx.error_state is ErrorState.ERROR_ACTIVE and tx.controller.tec == 0
        tx.send(_std(0x182))
        m.run_until(0.03)
        assert rx.recv(0).arbitration_id == 0x182
    finally:
        tx.shutdown()
        rx.shutdown()


def test_recovery_waits_for_the_recessive_bits_and_restart_is_immediate():
    m = Medium("restart", bitrate=500_000)
    tx, rx = _bus(m, auto_recover=False), _bus(m)
    try:
        m.corrupt(lambda msg: True, times=32)
        tx.send(_std(0x181))
        m.run_until(0.01)
        m.run_until(1.0)
        assert tx.state is can.BusState.ERROR  # no automatic recovery
        tx.state = can.BusState.ACTIVE  # a host restart, as python-can sets it
        assert tx.error_state is ErrorState.ERROR_ACTIVE and tx.controller.tec == 0
    finally:
        tx.shutdown()
        rx.shutdown()


def test_auto_recovery_needs_128_sequences_of_11_recessive_bits():
    m = Medium("count", bitrate=500_000)
    tx, rx = _bus(m), _bus(m)
    try:
        m.corrupt(lambda msg: msg.arbitration_id == 0x181, times=32)
        tx.send(_std(0x181))
        # 32 destroyed attempts, each the frame up to its ACK delimiter plus an error frame
        bits = round(m.wire_time(_std(0x181)) * 500_000) - 10 + 17
        t_off = 32 * bits / 500_000
        m.run_until(t_off)
        assert tx.error_state is ErrorState.BUS_OFF
        need = RECOVERY_SEQUENCES * 11 / 500_000  # 2.816 ms of idle wire
        m.run_until(t_off + need * 0.5)
        m.run_until(t_off + need * 0.99)
        assert tx.error_state is ErrorState.BUS_OFF
        m.run_until(t_off + need * 1.01)
        assert tx.error_state is ErrorState.ERROR_ACTIVE
    finally:
        tx.shutdown()
        rx.shutdown()


def test_frames_of_other_controllers_count_towards_recovery():
    m = Medium("busy", bitrate=500_000)
    tx, other, rx = _bus(m), _bus(m), _bus(m)
    try:
        m.corrupt(lambda msg: msg.arbitration_id == 0x181, times=32)
        tx.send(_std(0x181))
        bits = round(m.wire_time(_std(0x181)) * 500_000) - 10 + 17
        m.run_until(32 * bits / 500_000)
        assert tx.error_state is ErrorState.BUS_OFF
        # 127 back-to-back frames of another node: each ends in 11 recessive bits, but that
        # is 127 sequences, one short of 128
        for k in range(127):
            other.send(_std(0x200 + k))
        m.run_until(m.now + sum(m.wire_time(_std(0x200 + k)) for k in range(127)))
        assert m.pending == 0
        assert tx.error_state is ErrorState.BUS_OFF
        m.run_until(m.now + 11 / 500_000)  # 11 idle bits: the 128th sequence
        assert tx.error_state is ErrorState.ERROR_ACTIVE
    finally:
        for b in (tx, other, rx):
            b.shutdown()


def test_error_rate_is_seeded_and_reproducible():
    def run() -> tuple[int, int, list[float]]:
        m = Medium("rate", bitrate=1_000_000)
        tx, rx = _bus(m), _bus(m)
        try:
            m.error_rate(0.2, seed=7)
            for i in range(50):
                tx.send(_std(0x100 + i))
            m.run_until(1.0)
            stamps = [rx.recv(0).timestamp for _ in range(50)]
            return m.stats.error_frames, m.stats.retransmissions, stamps
        finally:
            tx.shutdown()
            rx.shutdown()

    first, second = run(), run()
    assert first == second
    assert 0 < first[0] == first[1] < 50
    with pytest.raises(WireFaultError, match="probability"):
        Medium("bad").error_rate(1.5)
