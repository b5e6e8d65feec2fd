"""Hostile ZeroMQ and NMT inputs: a second broker on a broker's ipc:// sockets, two senders of
one node id, garbage ZeroMQ messages into a broker, malformed boot-ups and heartbeats.

Before: a second ``bess-hil broker`` on an ipc:// or named channel bound the first one's
socket files (ZeroMQ's ipc bind removes what is there), took its buses over and removed both
files when it ended; two ``bess-hil node --node-id 2`` went unnoticed (the boot-up wait took
either's announcement).
"""

from __future__ import annotations

import math
import os
import random
import signal
import socket
import struct
import subprocess
import sys
import time

import can
import pytest
import zmq
from waiting import DEADLINE_S, wait_until

from bus_sim.core.bootup import wait_for_boot_ups
from bus_sim.zmqbus import Broker, BrokerError, ZmqBus, endpoints, framing
from dbc.codec import get_codec
from dbc.errors import BessHilError, RunError
from dbc.nmt import NMT_ID, NmtState

# -- defect 1: a second broker on the same ipc:// sockets ----------------------------------------


def _broker(channel: str, env=None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "bus_sim", "broker", channel],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.communicate(timeout=DEADLINE_S)


def _serving(paths) -> bool:
    return all(os.path.exists(p) for p in paths)


def _bus(channel: str) -> ZmqBus:
    bus = can.Bus(interface="zmq", channel=channel, ready_timeout=DEADLINE_S)
    assert isinstance(bus, ZmqBus)
    return bus


def _round_trip(channel: str, arbitration_id: int = 0x123) -> bool:
    """A frame from one bus reaches another through the broker of ``channel``."""
    tx, rx = _bus(channel), _bus(channel)
    try:
        tx.send(can.Message(arbitration_id=arbitration_id, data=b"ok", is_extended_id=False))
        deadline = time.monotonic() + DEADLINE_S
        while time.monotonic() < deadline:
            msg = rx.recv(0.5)
            if msg is not None and msg.arbitration_id == arbitration_id:
                return bytes(msg.data) == b"ok"
        return False
    finally:
        tx.shutdown()
        rx.shutdown()


@pytest.mark.parametrize("form", ["ipc", "named"])
def test_a_second_broker_on_the_same_ipc_sockets_refuses_and_the_first_keeps_working(
    tmp_path, form
):
    env = None
    if form == "ipc":
        given = channel = f"ipc://{tmp_path}/bus"
    else:  # a bare name: ipc://<tmp>/bess-hil-zmq/NAME, with <tmp> this test's directory
        env = {**os.environ, "TMPDIR": str(tmp_path)}
        given, channel = "bess0", f"ipc://{tmp_path}/bess-hil-zmq/bess0"
    ep = endpoints(channel)
    paths = ep.ipc_paths()
    first = _broker(given, env)
    second = None
    try:
        wait_until(lambda: _serving(paths) or first.poll() is not None, "the first broker binds")
        assert first.poll() is None
        second = _broker(given, env)
        # before: the second one bound the sockets and ran until killed (a timeout here)
        _, err = second.communicate(timeout=DEADLINE_S)
        assert second.returncode == 2
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("bess-hil: error: broker on"), err
        assert f"served by another broker (pid {first.pid}" in err and ep.pub in err
        assert _serving(paths)  # the refused one removed nothing
        assert _round_trip(channel)  # the first one still carries frames
        first.send_signal(signal.SIGTERM)
        first.communicate(timeout=DEADLINE_S)
        assert first.returncode == 0
        assert not any(os.path.exists(p) for p in paths)  # its own files, removed at its end
        assert not any(os.path.exists(p + ".lock") for p in paths)
    finally:
        _stop(first)
        if second is not None:
            _stop(second)


def test_a_killed_broker_leaves_nothing_that_blocks_the_next(tmp_path):
    channel = f"ipc://{tmp_path}/bus"
    paths = endpoints(channel).ipc_paths()
    first = _broker(channel)
    try:
        wait_until(lambda: _serving(paths) or first.poll() is not None, "the broker binds")
        first.kill()  # SIGKILL: its socket files and lock files stay behind
        first.communicate(timeout=DEADLINE_S)
        assert _serving(paths)
    finally:
        _stop(first)
    with Broker(channel):
        assert _round_trip(channel)
    assert not any(os.path.exists(p) for p in paths)


def test_a_second_broker_in_the_same_process_refuses_too(tmp_path):
    channel = f"ipc://{tmp_path}/bus"
    with Broker(channel):
        with pytest.raises(BrokerError, match="served by another broker"):
            Broker(channel).close()
        assert _round_trip(channel)


def test_a_live_listener_without_a_lock_is_not_taken_over(tmp_path):
    channel = f"ipc://{tmp_path}/bus"
    pub = endpoints(channel).ipc_paths()[0]
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        listener.bind(pub)
        listener.listen()
        with pytest.raises(BrokerError, match="live listener"):  # before: bound over it
            Broker(channel).close()
        assert os.path.exists(pub)
    finally:
        listener.close()


def test_a_file_that_is_not_a_socket_is_left_alone(tmp_path):
    channel = f"ipc://{tmp_path}/bus"
    pub = endpoints(channel).ipc_paths()[0]
    with open(pub, "w") as fh:
        fh.write("keep me")
    with pytest.raises(BrokerError, match="exists and is not a socket"):  # before: removed it
        Broker(channel).close()
    with open(pub) as fh:
        assert fh.read() == "keep me"


# -- defect 2: two senders of one node id at the boot-up wait ------------------------------------


def _boot(node: int, t: float) -> can.Message:
    return can.Message(
        arbitration_id=0x700 + node, data=[NmtState.BOOT_UP], is_extended_id=False, timestamp=t
    )


@pytest.fixture
def virtual(request):
    """A python-can virtual bus for the simulator and one for the frames fed to it (which
    keeps their timestamps), on a channel of this test's own."""
    channel = f"hostile-{request.node.name}"
    sim = can.Bus(interface="virtual", channel=channel)
    feed = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    yield sim, feed
    sim.shutdown()
    feed.shutdown()


def _started(feed) -> bool:
    """Whether the simulator sent NMT "start" (it reached ``feed``)."""
    while (msg := feed.recv(0.05)) is not None:
        if msg.arbitration_id == NMT_ID and bytes(msg.data) == b"\x01\x00":
            return True
    return False


def _pre_op(node: int, t: float) -> can.Message:
    return can.Message(
        arbitration_id=0x700 + node,
        data=[NmtState.PRE_OPERATIONAL],
        is_extended_id=False,
        timestamp=t,
    )


def test_two_boot_ups_of_node_2_refuse_the_run_before_it_starts(virtual):
    sim, feed = virtual
    t0 = time.time()
    # a node sends one boot-up at its start and one for the wait's reset (CiA 301): three
    # apart are two senders
    for msg in (_boot(1, t0), _boot(2, t0 + 0.001), _boot(3, t0 + 0.002), _boot(2, t0 + 0.401),
                _boot(2, t0 + 0.801)):  # fmt: skip
        feed.send(msg)
    # before: the second announcement of node 2 was taken as node 2's and the run started
    with pytest.raises(BessHilError) as info:
        wait_for_boot_ups(sim, [1, 2, 3], timeout_s=5.0, settle_s=0.2)
    text = str(info.value)
    assert info.value.exit_code == 2 and "\n" not in text
    assert text.startswith("node 2: 3 boot-up announcements over 0.800 s")
    assert "--node-id 2" in text
    assert not _started(feed)


def test_two_pre_operational_trains_of_node_2_refuse_the_run(virtual):
    sim, feed = virtual
    t0 = time.time()
    for msg in (_boot(1, t0), _pre_op(2, t0), _pre_op(2, t0 + 0.1)):  # 0.5 s apart from one
        feed.send(msg)
    with pytest.raises(BessHilError, match="node 2: two pre-operational heartbeat announcements"):
        wait_for_boot_ups(sim, [1, 2], timeout_s=5.0, settle_s=0.2)
    assert not _started(feed)


def test_a_second_sender_heard_while_settling_refuses_the_run(virtual):
    sim, feed = virtual
    t0 = time.time()
    feed.send(_boot(1, t0))
    feed.send(_boot(2, t0))
    feed.send(can.Message(arbitration_id=0x123, data=b"x", is_extended_id=False))
    feed.send(_boot(2, t0 + 0.5))  # its own start and the reset's: one node
    feed.send(_boot(2, t0 + 1.0))  # arrives after every node was heard: in the settling
    with pytest.raises(BessHilError, match="node 2: 3 boot-up"):
        wait_for_boot_ups(sim, [1, 2], timeout_s=5.0, settle_s=0.3)


def test_one_node_announcing_itself_is_not_a_duplicate(virtual):
    sim, feed = virtual
    t0 = time.time()
    feed.send(_boot(2, t0))  # bess-hil node: one boot-up, then its heartbeat every 0.5 s
    feed.send(_boot(2, t0 + 0.01))  # the wait's reset came right after it: boots again
    for k in range(1, 4):
        feed.send(_pre_op(2, t0 + 0.01 + 0.5 * k))
    feed.send(_boot(1, t0 + 1.6))
    wait_for_boot_ups(sim, [1, 2], timeout_s=5.0, settle_s=0.1)
    assert _started(feed)


def test_a_node_that_handles_the_reset_late_is_not_a_duplicate(virtual):
    """Many node processes starting on two cores: a node boots, and handles the wait's reset
    (its second boot-up) more than a second later; that is one node, not two."""
    sim, feed = virtual
    t0 = time.time()
    feed.send(_boot(1, t0))
    feed.send(_boot(2, t0 + 0.01))
    feed.send(_pre_op(2, t0 + 0.51))
    feed.send(_boot(2, t0 + 1.3))  # the reset, handled late
    feed.send(_pre_op(2, t0 + 1.8))
    wait_for_boot_ups(sim, [1, 2], timeout_s=5.0, settle_s=0.1)
    assert _started(feed)


def test_the_wait_resets_every_node_first_and_a_failed_one_ends_the_run(virtual):
    """CiA 302-2: reset communication to all at the start; a wait that fails tells the nodes
    the run is over (RunEnd, reason NotStarted)."""
    sim, feed = virtual
    with pytest.raises(RunError):
        wait_for_boot_ups(sim, [1], timeout_s=0.2, settle_s=0.0)
    got = [(m.arbitration_id, bytes(m.data)) for m in iter(lambda: feed.recv(0.05), None)]
    assert got == [(NMT_ID, b"\x82\x00"), (0x6A0, bytes([0, 0, 0, 0, 3, 0, 0, 0]))]


def test_the_sim_command_refuses_two_senders_of_one_node_id_in_one_line(tmp_path, capsys):
    import threading

    from bus_sim.cli import main
    from hil_scenarios import shipped

    channel = f"hostile-sim-{os.getpid()}"
    stop = threading.Event()

    def announce() -> None:  # nodes 1..4 every 0.5 s, node 2 twice (two trains 0.05 s apart)
        with can.Bus(interface="virtual", channel=channel) as bus:
            while not stop.is_set():
                for node in (1, 2, 3, 4):
                    bus.send(_pre_op(node, 0.0))
                stop.wait(0.05)
                bus.send(_pre_op(2, 0.0))
                stop.wait(0.45)

    sender = threading.Thread(target=announce)
    sender.start()
    try:
        code = main(["sim", str(shipped("case1")), "-i", "virtual", "-c", channel,
                     "--startup-timeout", "20", "--duration-h", "0.01", "--timeout", "0.2",
                     "-o", str(tmp_path / "dup.mcap"), "-q"])  # fmt: skip
    finally:
        stop.set()
        sender.join(DEADLINE_S)
    err = capsys.readouterr().err
    assert code == 2
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("bess-hil: error: node 2: two pre-operational heartbeat"), err
    assert not (tmp_path / "dup.mcap").exists()


# -- the NMT master: a second sender that starts during the run ---------------------------------


class _Engine:
    """What :class:`bus_sim.core.nmt_master.NmtMaster` uses of its tick engine."""

    def __init__(self, ids, faults=()):
        self.ids = list(ids)
        self.scenario = type("Scenario", (), {"faults": list(faults)})()
        self.dt_h = 10 / 3600
        self.tick_now = 5
        self.tick_t_s = 50.0
        self.events: list[tuple] = []
        self.accounted: list[can.Message] = []
        self.log = None
        self.scripted_loss: set[int] = set()

    def event(self, t_h, kind, node=None, **detail):
        self.events.append((kind, node, detail))

    def account(self, msg, tick, t_s, accepted):
        self.accounted.append(msg)


def _master(ids=(1, 2, 3), faults=()):
    from bus_sim.core.nmt_master import NmtMaster

    engine = _Engine(ids, faults)
    return NmtMaster(engine), engine


def _beat(node: int, state: int, **kw) -> can.Message:
    return can.Message(arbitration_id=0x700 + node, data=[state], is_extended_id=False, **kw)


def test_a_boot_up_of_a_live_node_beyond_its_allowance_is_a_duplicate_node_event(capsys):
    master, engine = _master()
    assert master.take(_beat(2, NmtState.BOOT_UP))  # a late announcement from before the run
    assert engine.events == []
    assert master.take(_beat(2, NmtState.BOOT_UP))  # before: ignored like the first
    assert master.take(_beat(2, NmtState.BOOT_UP))
    assert [e[:2] for e in engine.events] == [("duplicate_node", 2)]
    assert master.duplicates == {2: 2}
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "node 2: a boot-up at tick 5" in err


def test_scripted_reboots_are_not_duplicates():
    from hil_scenarios.model import Fault

    master, engine = _master(faults=[Fault("reboot", 0.1, node=2), Fault("reboot", 0.2, node=2)])
    for _ in range(3):  # one late announcement and two reboots
        master.take(_beat(2, NmtState.BOOT_UP))
    assert engine.events == []
    master.take(_beat(2, NmtState.BOOT_UP))
    assert [e[:2] for e in engine.events] == [("duplicate_node", 2)]


# -- the adversarial pass: garbage to a broker ----------------------------------------------------


def _header(topic=0x123, dlc=1, n=0, ts=1.0, flags=0) -> bytes:
    return framing.HEADER.pack(topic, b"\x01" * 8, 0, ts, flags, dlc, n)


ZMQ_GARBAGE = {
    "empty": [b""],
    "one-byte": [b"\x00"],
    "short-header": [b"\x00" * (framing.HEADER.size - 1)],
    "channel-length-past-the-end": [_header(n=255) + b"ab"],
    "dlc-200": [_header(dlc=200) + b"\x00" * 8],
    "data-100-bytes": [_header(dlc=8) + b"\x00" * 100],
    "nan-timestamp": [_header(ts=math.nan) + b"\x01"],
    "bad-utf8-channel": [_header(n=4) + b"\xff\xfe\xfd\xfc\x01"],
    "random-64-bytes-x50": [random.Random(3).randbytes(64) for _ in range(50)],
    "one-megabyte": [random.Random(4).randbytes(1 << 20)],
    "multipart": [(b"\x00\x00\x01\x23", b"part two", b"three")],
}


@pytest.mark.parametrize("key", list(ZMQ_GARBAGE))
def test_garbage_messages_into_a_broker_are_skipped_and_it_keeps_forwarding(tmp_path, key):
    channel = f"ipc://{tmp_path}/bus"
    ctx = zmq.Context.instance()
    with Broker(channel):
        rx, tx = _bus(channel), _bus(channel)
        raw = ctx.socket(zmq.PUB)
        raw.linger = 0
        raw.connect(endpoints(channel).pub)
        try:
            seen = []
            deadline = time.monotonic() + DEADLINE_S
            # the raw PUB has rx's subscription once connected: send until something arrives
            while not seen and rx.frames_malformed == 0 and time.monotonic() < deadline:
                for body in ZMQ_GARBAGE[key]:
                    if isinstance(body, tuple):
                        raw.send_multipart(list(body))
                    else:
                        raw.send(body)
                msg = rx.recv(0.05)  # never raises on garbage
                if msg is not None:
                    seen.append(msg)
            assert seen or rx.frames_malformed, "nothing of the garbage reached the bus"
            tx.send(can.Message(arbitration_id=0x7EE, data=b"end", is_extended_id=False))
            while time.monotonic() < deadline:
                msg = rx.recv(0.5)
                if msg is not None and msg.arbitration_id == 0x7EE and bytes(msg.data) == b"end":
                    break
            else:
                pytest.fail("the broker stopped forwarding after the garbage")
        finally:
            raw.close()
            rx.shutdown()
            tx.shutdown()


RAW_SOCKET_GARBAGE = {
    "http-request": b"GET / HTTP/1.0\r\n\r\n",
    "zmtp-greeting-with-a-bogus-mechanism": b"\xff" + b"\x00" * 8 + b"\x7f\x03\x00BOGUS" + b"\x00" * 15,
    "random-4-kib": random.Random(5).randbytes(4096),
    "connect-and-close": b"",
}  # fmt: skip


def test_a_probe_of_another_bus_with_garbage_after_it_is_dropped_quietly(tmp_path):
    channel = f"ipc://{tmp_path}/bus"
    with Broker(channel):
        bus = _bus(channel)
        try:
            body = framing.PROBE_TOPIC + random.Random(2).randbytes(40)
            assert bus._take(body) is None and bus.frames_malformed == 0
        finally:
            bus.shutdown()
        assert _round_trip(channel)


@pytest.mark.parametrize("key", list(RAW_SOCKET_GARBAGE))
def test_non_zeromq_bytes_on_the_broker_sockets_leave_it_working(tmp_path, key):
    channel = f"ipc://{tmp_path}/bus"
    with Broker(channel):
        for path in endpoints(channel).ipc_paths():
            for _ in range(5):
                with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                    s.connect(path)
                    if RAW_SOCKET_GARBAGE[key]:
                        s.sendall(RAW_SOCKET_GARBAGE[key])
        assert _round_trip(channel)


# -- the adversarial pass: malformed boot-ups and heartbeats ----------------------------------------

NOT_A_BOOT_UP_OF_NODE_2 = {
    "extended-0x702": dict(arbitration_id=0x702, data=[0], is_extended_id=True),
    "remote-0x702": dict(arbitration_id=0x702, is_remote_frame=True, dlc=1),
    "error-frame-0x702": dict(arbitration_id=0x702, data=[0], is_error_frame=True),
    "dlc-0": dict(arbitration_id=0x702, data=[]),
    "dlc-2": dict(arbitration_id=0x702, data=[0, 0]),
    "fd-0x702": dict(arbitration_id=0x702, data=[0], is_fd=True),
    "operational-heartbeat": dict(arbitration_id=0x702, data=[NmtState.OPERATIONAL]),
    "stopped-heartbeat": dict(arbitration_id=0x702, data=[NmtState.STOPPED]),
    "unknown-state-0x42": dict(arbitration_id=0x702, data=[0x42]),
    "node-0-heartbeat": dict(arbitration_id=0x700, data=[0]),
    "node-9-not-in-the-run": dict(arbitration_id=0x709, data=[0]),
    "node-127": dict(arbitration_id=0x77F, data=[0]),
    "id-0x780-beyond-canopen": dict(arbitration_id=0x780, data=[0]),
    "nmt-start-node-200": dict(arbitration_id=NMT_ID, data=[0x01, 200]),
    "nmt-3-bytes": dict(arbitration_id=NMT_ID, data=[0x81, 2, 0]),
    "nmt-unknown-command": dict(arbitration_id=NMT_ID, data=[0x99, 2]),
}


@pytest.mark.parametrize("key", list(NOT_A_BOOT_UP_OF_NODE_2))
def test_a_malformed_announcement_neither_boots_node_2_nor_makes_it_a_duplicate(virtual, key):
    sim, feed = virtual
    t0 = time.time()
    feed.send(_boot(1, t0))
    for i in range(3):
        fields = {"is_extended_id": False, **NOT_A_BOOT_UP_OF_NODE_2[key]}
        feed.send(can.Message(timestamp=t0 + 0.001 * i, **fields))
    with pytest.raises(
        RunError, match=r"no boot-up or pre-operational heartbeat from node\(s\) 2 "
    ):
        wait_for_boot_ups(sim, [1, 2], timeout_s=0.5, settle_s=0.0)
    # and a real boot-up of node 2 right after it is the first one, not a second sender's
    feed.send(_boot(1, t0 + 0.003))
    feed.send(_boot(2, t0 + 0.004))
    wait_for_boot_ups(sim, [1, 2], timeout_s=5.0, settle_s=0.0)


def test_one_boot_up_delivered_twice_is_not_a_second_sender(virtual):
    sim, feed = virtual
    t0 = time.time()
    for msg in (_boot(2, t0), _boot(2, t0), _boot(1, t0 + 0.01)):  # the same frame twice
        feed.send(msg)
    wait_for_boot_ups(sim, [1, 2], timeout_s=5.0, settle_s=0.0)
    assert _started(feed)


def test_an_announcement_without_a_timestamp_is_timed_at_its_receipt(virtual):
    sim, feed = virtual
    for t in (0.0, math.nan):  # two heartbeats of node 2 at once, without usable times
        feed.send(_pre_op(2, t))
    with pytest.raises(BessHilError, match="node 2: two pre-operational heartbeat"):
        wait_for_boot_ups(sim, [2], timeout_s=5.0, settle_s=0.1)


MASTER_GARBAGE = {
    "extended-boot-up": (dict(data=[0], is_extended_id=True), 0),
    "dlc-0": (dict(data=[]), 0),
    "dlc-8": (dict(data=[0] * 8), 0),
    "remote": (dict(is_remote_frame=True, dlc=1), 0),
    "error-frame": (dict(data=[0], is_error_frame=True), 0),
    "unknown-state": (dict(data=[0x42]), 1),
}


@pytest.mark.parametrize("key", list(MASTER_GARBAGE))
def test_the_nmt_master_takes_no_malformed_heartbeat_for_a_second_sender(key):
    master, engine = _master()
    fields, accounted = MASTER_GARBAGE[key]
    for _ in range(5):
        master.take(can.Message(arbitration_id=0x702, **{"is_extended_id": False, **fields}))
    assert master.duplicates == {} and engine.events == []
    assert len(engine.accounted) == 5 * accounted
    assert master.take(_beat(9, NmtState.BOOT_UP)) is False  # not a node of the run


def test_the_adversarial_pass_has_at_least_thirty_zmq_and_nmt_inputs():
    assert (
        len(ZMQ_GARBAGE) + len(RAW_SOCKET_GARBAGE) + len(NOT_A_BOOT_UP_OF_NODE_2)
        + len(MASTER_GARBAGE) >= 30
    )  # fmt: skip


def test_wire_header_size_is_what_the_garbage_assumes():
    assert framing.HEADER.size == struct.calcsize(">I8sIdBBB") == 27
    assert get_codec().frame_id("Heartbeat", 2) == 0x702
