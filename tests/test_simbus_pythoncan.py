"""The simulated bus as a python-can interface: entry point, registry, free-running clocks,
python-can tools (Notifier, Logger) and a clean shutdown."""

from __future__ import annotations

import threading
import time

import can
import pytest
from waiting import DEADLINE_S, blocked_in, wait_until

from bus_sim.simbus import Medium, SimBus, shared_channels, shared_medium

pytest_plugins = ["pytester"]


def _std(i: int, data: bytes = b"\x01") -> can.Message:
    return can.Message(arbitration_id=i, is_extended_id=False, data=data)


def test_the_interface_is_registered_through_the_entry_point():
    assert "simbus" in can.interfaces.VALID_INTERFACES
    with can.Bus(interface="simbus", channel="ep") as bus:
        assert isinstance(bus, SimBus)
        assert bus.medium.clock == "sim"  # a shared medium runs free without a driver
        assert {"interface": "simbus", "channel": "ep"} in can.detect_available_configs("simbus")


def test_shared_channel_is_created_on_first_open_and_removed_with_the_last_bus():
    assert "reg" not in shared_channels()
    a = can.Bus(interface="simbus", channel="reg", bitrate=250_000)
    b = can.Bus(interface="simbus", channel="reg")
    assert shared_channels()["reg"] == 2 and a.medium is b.medium
    assert shared_medium("reg").bitrate == 250_000
    with pytest.raises(can.CanInitializationError, match="bitrate"):
        can.Bus(interface="simbus", channel="reg", bitrate=500_000)
    a.shutdown()
    assert shared_channels()["reg"] == 1
    b.shutdown()
    b.shutdown()  # twice is fine
    assert "reg" not in shared_channels()
    with pytest.raises(can.CanOperationError, match="closed"):
        b.send(_std(1))


def test_free_running_simulated_clock_follows_the_send_order():
    with (
        can.Bus(interface="simbus", channel="free") as tx,
        can.Bus(interface="simbus", channel="free") as rx,
    ):
        m = tx.medium
        tx.send(_std(0x300))
        tx.send(_std(0x100))  # sent later: leaves later despite the higher priority
        first, second = rx.recv(0), rx.recv(0)
        assert [first.arbitration_id, second.arbitration_id] == [0x300, 0x100]
        ifs = 3 / m.bitrate  # timestamps at the end of EOF, before the interframe space
        assert first.timestamp == pytest.approx(m.wire_time(first) - ifs)
        assert second.timestamp == pytest.approx(first.timestamp + m.wire_time(second))
        m.run_until(1.0)  # idle time may be inserted
        tx.send(_std(0x200))
        assert rx.recv(0).timestamp == pytest.approx(1.0 + m.wire_time(_std(0x200)) - ifs)
        assert m.stats.slots == []  # no slots without a driver


def test_free_running_listener_reply_is_not_nested_in_the_delivery():
    m = Medium("nest", clock="sim")
    order = []
    with (
        SimBus("nest", medium=m) as tx,
        SimBus("nest", medium=m) as echo,
        SimBus("nest", medium=m) as log,
    ):

        def reply(msg):
            order.append(("echo got", msg.arbitration_id))
            if msg.arbitration_id == 0x10:
                echo.send(_std(0x11))
                order.append(("echo sent", 0x11))

        echo.set_listener(reply)
        log.set_listener(lambda msg: order.append(("log got", msg.arbitration_id)))
        tx.send(_std(0x10))
    assert order == [("echo got", 0x10), ("echo sent", 0x11), ("log got", 0x10), ("log got", 0x11)]


def test_wall_clock_timestamps_are_epoch_seconds():
    m = Medium("wall", clock="wall")
    with SimBus("wall", medium=m) as tx, SimBus("wall", medium=m) as rx:
        before = time.time()
        tx.send(_std(0x123))
        msg = rx.recv(2.0)  # delivered by the medium's thread when its EOF has ended
        assert before < msg.timestamp <= time.time()


def test_notifier_and_logger_work_on_the_simulated_bus(tmp_path):
    path = tmp_path / "trace.asc"
    with (
        can.Bus(interface="simbus", channel="tools") as tx,
        can.Bus(interface="simbus", channel="tools") as rx,
    ):
        reader = can.BufferedReader()
        logger = can.Logger(str(path))
        notifier = can.Notifier(rx, [reader, logger], timeout=0.05)
        try:
            for i in range(5):
                tx.send(_std(0x181 + i, bytes([i])))
            got = [reader.get_message(1.0) for _ in range(5)]
        finally:
            notifier.stop()
            logger.stop()
    assert [g.arbitration_id for g in got] == [0x181 + i for i in range(5)]
    logged = [m for m in can.LogReader(str(path)) if not m.is_error_frame]
    assert [(m.arbitration_id, bytes(m.data)) for m in logged] == [
        (0x181 + i, bytes([i])) for i in range(5)
    ]


def test_shutdown_wakes_a_blocked_recv_in_another_thread():
    bus = can.Bus(interface="simbus", channel="wake")
    errors = []

    def reader():
        try:
            bus.recv()  # no timeout: blocks until shutdown
        except can.CanOperationError as exc:
            errors.append(exc)

    t = threading.Thread(target=reader, name="simbus-reader")
    t.start()
    try:
        # shut down only once the reader is blocked in recv (not before it got there)
        wait_until(lambda: blocked_in(t.ident, "_recv_internal"), "the reader blocked in recv()")
    finally:
        bus.shutdown()
    t.join(DEADLINE_S)
    assert not t.is_alive()
    assert errors and "closed" in str(errors[0])


def test_sends_from_several_threads_are_all_delivered_in_order_of_transmission():
    with can.Bus(interface="simbus", channel="threads") as rx:
        buses = [can.Bus(interface="simbus", channel="threads") for _ in range(4)]
        try:
            threads = [
                threading.Thread(
                    target=lambda b=b, k=k: [b.send(_std(0x100 + k, bytes([j]))) for j in range(50)]
                )
                for k, b in enumerate(buses)
            ]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            got = [rx.recv(0) for _ in range(200)]
            assert rx.recv(0) is None
            stamps = [g.timestamp for g in got]
            assert stamps == sorted(stamps)
            assert rx.medium.stats.frames == 200
        finally:
            for b in buses:
                b.shutdown()


def test_the_leak_fixture_catches_a_simbus_bus_left_open(pytester):
    from pathlib import Path

    pytester.makeconftest(Path(__file__).with_name("conftest.py").read_text())
    pytester.makepyfile(
        """
        import can

        KEEP = []

        def test_leaks_simbus():
            KEEP.append(can.Bus(interface="simbus", channel="leak-test"))

        def test_clean():
            with can.Bus(interface="simbus", channel="clean-test"):
                pass
        """
    )
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider")
    result.assert_outcomes(passed=2, errors=1)
    result.stdout.fnmatch_lines(["*buses left open*simbus*leak-test*"])


def test_send_periodic_runs_on_a_free_running_channel_and_stops_at_shutdown():
    rx = can.Bus(interface="simbus", channel="periodic")
    tx = can.Bus(interface="simbus", channel="periodic")
    try:
        tx.send_periodic(_std(0x700, b"\x05"), period=0.01)
        got = [rx.recv(DEADLINE_S) for _ in range(3)]
        assert [g.arbitration_id for g in got] == [0x700] * 3
        stamps = [g.timestamp for g in got]
        assert stamps == sorted(stamps)
    finally:
        tx.shutdown()  # stops the periodic task's thread
        rx.shutdown()
