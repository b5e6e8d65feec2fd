"""The zmq interface (bus_sim/zmqbus/): every python-can field survives the proxy, filters are
ZeroMQ subscriptions, own frames stay home, sequence gaps are counted, the probe makes the
first frames of a bus arrive, and `bess-hil broker` runs the proxy on its own."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import can
import pytest
import zmq
from waiting import DEADLINE_S

from bus_sim.cli import main
from bus_sim.zmqbus import Broker, ChannelError, ZmqBus, endpoints, framing, topics
from bus_sim.zmqbus.sequence import GapCounter


@pytest.fixture
def channel(tmp_path):
    ch = f"ipc://{tmp_path}/bus"
    with Broker(ch):
        yield ch


def _bus(channel, **kw) -> ZmqBus:
    bus = can.Bus(interface="zmq", channel=channel, **kw)
    assert isinstance(bus, ZmqBus)
    return bus


#: The end marker: a sender sends it after the frames under test. ZeroMQ keeps one sender's
#: order through the proxy, and the proxy hands every subscriber the frames in the one order it
#: forwards them, so once a bus has the marker it has every earlier frame (of that sender, and
#: of any other sender whose frames an observer had before the marker was sent) that it will
#: ever get: a drain ends on the marker, not on a guessed stretch of silence.
END = 0x7EE
END_FILTER = {"can_id": END, "can_mask": 0x7FF, "extended": False}


def _end(bus) -> None:
    bus.send(can.Message(arbitration_id=END, data=b"end", is_extended_id=False))


def _drain(bus, ends: int = 1, timeout: float = DEADLINE_S) -> list[can.Message]:
    """The frames ``bus`` receives until ``ends`` end markers (not returned); ``timeout`` only
    bounds a hang."""
    out: list[can.Message] = []
    deadline = time.monotonic() + timeout
    while ends:
        msg = bus.recv(max(deadline - time.monotonic(), 0.0))
        if msg is None:
            pytest.fail(f"no end marker within {timeout:g} s; received {out}")
        if msg.arbitration_id == END and not msg.is_extended_id:
            ends -= 1
        else:
            out.append(msg)
    return out


FIELDS = (
    "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "is_fd",
    "bitrate_switch", "error_state_indicator", "dlc", "data", "timestamp", "channel",
)  # fmt: skip


def test_every_field_survives_the_round_trip(channel):
    sent = [
        can.Message(arbitration_id=0x123, data=b"\x01\x02\x03", is_extended_id=False,
                    timestamp=1700000000.125, channel="bess0"),
        can.Message(arbitration_id=0x1ABCDEF0, data=bytes(range(8)), is_extended_id=True,
                    timestamp=12.5),
        can.Message(arbitration_id=0x7FF, is_remote_frame=True, dlc=6, is_extended_id=False,
                    timestamp=1.0, channel="x"),
        can.Message(arbitration_id=0x0, is_error_frame=True, data=b"\x04\x00\x00\x00\x00\x00\x00\x00",
                    timestamp=2.0, channel="err"),
        can.Message(arbitration_id=0x18FF00F1, is_fd=True, bitrate_switch=True,
                    error_state_indicator=True, data=bytes(range(64)), timestamp=3.25,
                    channel="fd"),
        can.Message(arbitration_id=0x10, is_fd=True, data=bytes(12), dlc=12, is_extended_id=False,
                    timestamp=4.0, channel="fd"),
    ]  # fmt: skip
    a, b = _bus(channel), _bus(channel)
    try:
        for m in sent:
            a.send(m)
        _end(a)
        got = _drain(b)
    finally:
        a.shutdown()
        b.shutdown()
    assert len(got) == len(sent)
    for s, g in zip(sent, got):
        for name in FIELDS:
            want = getattr(s, name) if name != "channel" or s.channel else channel
            assert getattr(g, name) == want, (name, s, g)
        assert g.is_rx
        assert g.equals(s, timestamp_delta=0.0) or s.channel is None


def test_timestamp_of_a_message_without_one_is_the_send_time(channel):
    a, b = _bus(channel), _bus(channel)
    try:
        before = time.time()
        a.send(can.Message(arbitration_id=0x55, data=b"\x00", is_extended_id=False))
        got = b.recv(DEADLINE_S)
    finally:
        a.shutdown()
        b.shutdown()
    assert got is not None and before <= got.timestamp <= time.time()
    assert got.channel == channel


def test_filters_are_subscriptions_and_a_bus_gets_only_what_it_subscribed(channel):
    exact = [{"can_id": 0x181, "can_mask": 0x7FF, "extended": False}]
    assert topics(exact) == {framing.topic(0x181, False)}
    assert len(topics([{"can_id": 0x180, "can_mask": 0x7F0, "extended": False}])) == 16
    # no "extended" key: 0x7FF leaves 18 extended bits free -> everything, python-can filters
    assert topics([{"can_id": 0x181, "can_mask": 0x7FF}]) == {b""}
    assert topics([{"can_id": 0x181 | 0x20000000, "can_mask": 0x7FF}]) == {b""}  # inverted
    assert topics(None) == {b""}
    # no "extended" key, bits above 11 wanted: no standard id matches, one extended does
    ext_only = [{"can_id": 0x18FF0123, "can_mask": 0x1FFFFFFF}]
    assert topics(ext_only) == {framing.topic(0x18FF0123, True)}
    tx = _bus(channel)
    # each bus also takes the end marker (its own exact filter)
    only = _bus(channel, can_filters=[*exact, END_FILTER])
    masked = _bus(
        channel,
        can_filters=[{"can_id": 0x180, "can_mask": 0x7F0, "extended": False}, END_FILTER],
    )
    wide = _bus(channel, can_filters=[{"can_id": 0x181, "can_mask": 0x7FF}, END_FILTER])
    ext29 = _bus(channel, can_filters=[{"can_id": 0x40181, "can_mask": 0x1FFFFFFF}, END_FILTER])
    try:
        ids = [(0x181, False), (0x182, False), (0x191, False), (0x181, True), (0x40181, True)]
        for i, ext in ids:
            tx.send(can.Message(arbitration_id=i, is_extended_id=ext, data=b"\x01"))
        _end(tx)
        got = {name: [(m.arbitration_id, m.is_extended_id) for m in _drain(bus)]
               for name, bus in (("only", only), ("masked", masked), ("wide", wide), ("ext", ext29))}  # fmt: skip
        # filtered in ZeroMQ: the exact bus never even received the others (0x181 and the end)
        assert only.frames_received == 2
    finally:
        for bus in (tx, only, masked, wide, ext29):
            bus.shutdown()
    assert got["only"] == [(0x181, False)]
    assert got["masked"] == [(0x181, False), (0x182, False)]
    assert got["wide"] == [(0x181, False), (0x181, True), (0x40181, True)]
    assert got["ext"] == [(0x40181, True)]  # not the standard 0x181


def test_set_filters_changes_the_subscriptions(channel):
    tx, rx = (
        _bus(channel),
        _bus(channel, can_filters=[{"can_id": 1, "can_mask": 0x7FF, "extended": False}]),
    )
    try:
        rx.set_filters([{"can_id": 2, "can_mask": 0x7FF, "extended": False}, END_FILTER])
        for i in (1, 2):
            tx.send(can.Message(arbitration_id=i, is_extended_id=False))
        _end(tx)
        got = [m.arbitration_id for m in _drain(rx)]
    finally:
        tx.shutdown()
        rx.shutdown()
    assert got == [2]


def test_own_frames_only_when_asked(channel):
    plain, own, other = _bus(channel), _bus(channel, receive_own_messages=True), _bus(channel)
    try:
        plain.send(can.Message(arbitration_id=0x10, is_extended_id=False))
        _end(plain)
        # other has plain's frames: the proxy forwarded them before own sends anything, so
        # every bus gets them before own's end marker
        got_other = _drain(other)
        own.send(can.Message(arbitration_id=0x11, is_extended_id=False))
        _end(own)
        got_other += _drain(other)
        # plain: its own two frames come back and are dropped, then own's two; own: plain's
        # two, then its own two back
        got_plain, got_own = _drain(plain), _drain(own, ends=2)
    finally:
        for bus in (plain, own, other):
            bus.shutdown()
    assert [m.arbitration_id for m in got_plain] == [0x11]
    # two senders: the proxy fair-queues them, so only each sender's own order is kept
    assert sorted((m.arbitration_id, m.is_rx) for m in got_own) == [(0x10, True), (0x11, False)]
    assert sorted(m.arbitration_id for m in got_other) == [0x10, 0x11]


def test_sequence_gaps_are_counted(channel):
    rx = _bus(channel)
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    try:
        pub.connect(endpoints(channel).pub)
        sender = b"rawsend1"
        probe_sub = ctx.socket(zmq.SUB)  # wait until the raw socket reaches the proxy
        probe_sub.connect(endpoints(channel).sub)
        probe_sub.subscribe(framing.PROBE_TOPIC + sender)
        while not probe_sub.poll(20):
            pub.send(framing.probe(sender))
        probe_sub.close(0)
        msg = can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False)
        other = can.Message(arbitration_id=0x182, data=b"\x02", is_extended_id=False)
        for seq in (0, 1, 4, 5, 9):  # 2, 3 and 6..8 lost: 5 frames
            pub.send(framing.encode(msg, sender, seq, 1.0, b""))
        for seq in (0, 1, 2):  # another identifier: its own sequence, no gap
            pub.send(framing.encode(other, sender, seq, 1.0, b""))
        pub.send(b"\x00\x00\x01\x81 too short")  # not frames: skipped and counted
        pub.send(framing.encode(other, sender, 3, 1.0, b"") + bytes(70))
        end = can.Message(arbitration_id=END, data=b"end", is_extended_id=False)
        pub.send(framing.encode(end, sender, 0, 1.0, b""))  # its own identifier: no gap
        got = _drain(rx)
    finally:
        pub.close(0)
        ctx.term()
        rx.shutdown()
    assert len(got) == 8
    # received: the 8 frames and the end marker
    assert rx.frames_lost == 5 and rx.frames_received == 9 and rx.frames_reordered == 0
    assert rx.stats() == {"sent": 0, "received": 9, "lost": 5, "reordered": 0, "malformed": 2}


def test_gap_counter_wraps_and_counts_steps_back():
    g = GapCounter()
    k = b"k" * 12
    for seq in (2**32 - 2, 2**32 - 1, 0, 2):
        g.see(k, seq)
    assert (g.lost, g.reordered) == (1, 0)
    g.see(k, 1)
    assert g.reordered == 1


def test_the_first_frames_of_a_new_bus_arrive(channel):
    """ZeroMQ subscribes asynchronously; the probe at open makes a new bus's frames go out
    only once its peers' subscriptions are in place: none of the first 2000 is lost."""
    rx = _bus(
        channel, can_filters=[{"can_id": 0x200, "can_mask": 0x7FF, "extended": False}, END_FILTER]
    )
    tx = _bus(channel)
    try:
        for k in range(2000):
            tx.send(
                can.Message(arbitration_id=0x200, data=k.to_bytes(2, "big"), is_extended_id=False)
            )
        _end(tx)
        got = _drain(rx)
        sent = tx.frames_sent
    finally:
        tx.shutdown()
        rx.shutdown()
    assert sent == 2001  # and the end marker
    assert [int.from_bytes(m.data, "big") for m in got] == list(range(2000))
    assert rx.frames_lost == 0


def test_a_sub_millisecond_timeout_returns_none(channel):
    with _bus(channel) as bus:
        for timeout in (0.0008, 0.0001, 0.0):
            assert bus.recv(timeout) is None


@pytest.mark.wallclock
def test_a_sub_millisecond_timeout_sleeps_instead_of_spinning(channel):
    # ZeroMQ polls in whole milliseconds: a wait of less than one must not become a busy
    # loop (a node timer waits that long before nearly every firing)
    with _bus(channel) as bus:
        wall0, cpu0 = time.monotonic(), time.thread_time()
        for _ in range(200):
            assert bus.recv(0.0008) is None
        wall, cpu = time.monotonic() - wall0, time.thread_time() - cpu0
    assert wall >= 200 * 0.0008
    assert cpu < 0.5 * wall, (cpu, wall)


def test_no_broker_is_one_clear_error(tmp_path):
    with pytest.raises(
        can.CanInitializationError, match="no proxy answered within 0.3 s.*bess-hil broker"
    ):
        can.Bus(interface="zmq", channel=f"ipc://{tmp_path}/none", ready_timeout=0.3)


def test_one_channel_names_both_endpoints():
    tcp = endpoints("tcp://127.0.0.1:5555")
    assert (tcp.pub, tcp.sub) == ("tcp://127.0.0.1:5555", "tcp://127.0.0.1:5556")
    ipc = endpoints("ipc:///run/b/bus")
    assert (ipc.pub, ipc.sub) == ("ipc:///run/b/bus.pub", "ipc:///run/b/bus.sub")
    both = endpoints("tcp://a:1,ipc:///x")
    assert (both.pub, both.sub) == ("tcp://a:1", "ipc:///x")
    assert endpoints("bess0").pub.endswith("/bess-hil-zmq/bess0.pub")
    for bad, why in (("tcp://h", "HOST:PORT"), ("tcp://h:65535", "1..65534"), ("udp://h:1", "not supported"),
                     ("", "give ipc://"), ("a,b", "PUB_ENDPOINT"), ("ipc://" + "x" * 120, "longer")):  # fmt: skip
        with pytest.raises(ChannelError, match=why):
            endpoints(bad)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_broker_command_over_tcp_loopback():
    port = _free_port()
    ch = f"tcp://127.0.0.1:{port}"
    proc = subprocess.Popen([sys.executable, "-m", "bus_sim", "broker", ch],
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        a = _bus(ch, ready_timeout=20)
        b = _bus(ch, ready_timeout=20)
        a.send(can.Message(arbitration_id=0x42, data=b"hi", is_extended_id=False))
        got = b.recv(DEADLINE_S)
        a.shutdown()
        b.shutdown()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert got is not None and bytes(got.data) == b"hi"
    assert proc.returncode == 0, err
    assert f"publish at {ch}, subscribe at tcp://127.0.0.1:{port + 1}" in err


def test_broker_command_bad_channel_and_address_in_use(tmp_path, capsys):
    assert main(["broker", "udp://x:1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bess-hil: error: channel 'udp://x:1': transport udp:// not supported")
    assert len(err.strip().splitlines()) == 1
    ch = f"ipc://{tmp_path}/b"
    with Broker(ch):
        port = _free_port()
        with socket.socket() as s:
            s.bind(("127.0.0.1", port))
            s.listen()
            assert main(["broker", f"tcp://127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err
    assert "cannot bind" in err and len(err.strip().splitlines()) == 1


def test_broker_statistics_and_ipc_files_removed(tmp_path):
    ch = f"ipc://{tmp_path}/s"
    with Broker(ch) as broker:
        a, b = _bus(ch), _bus(ch)
        for _ in range(10):
            a.send(can.Message(arbitration_id=1, is_extended_id=False))
        _end(a)
        assert len(_drain(b)) == 10
        stats = broker.statistics()
        a.shutdown()
        b.shutdown()
        assert os.path.exists(f"{tmp_path}/s.pub")
    assert stats["frontend_msgs_in"] >= 10 and stats["backend_msgs_out"] >= 10
    assert not os.path.exists(f"{tmp_path}/s.pub") and not os.path.exists(f"{tmp_path}/s.sub")


def test_an_in_process_run_on_zmq_starts_its_own_proxy_and_equals_the_virtual_bus(tmp_path):
    import numpy as np
    from scenario_files import shortened

    from bus_sim.logs.log_trace import load_run
    from bus_sim.runners import run
    from hil_scenarios.loader import load_scenario

    scenario = load_scenario(shortened("case1", tmp_path, 0.25))
    zmq_log, virtual_log = tmp_path / "zmq.mcap", tmp_path / "virtual.mcap"
    result = run(scenario, str(zmq_log), interface="zmq")  # no channel: a private proxy
    assert result.result.timeouts == 0
    run(scenario, str(virtual_log), interface="virtual")
    a, b = load_run(str(zmq_log)), load_run(str(virtual_log))
    for name in ("phat", "ehat", "power", "soc"):
        assert np.array_equal(getattr(a.trace, name), getattr(b.trace, name)), name
