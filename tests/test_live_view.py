"""The live Foxglove view (issue 31): ``run --live``, ``sim --live``, ``replay --live``.

A WebSocket client offering subprotocol ``foxglove.sdk.v1`` (the ``websockets`` package)
connects to the server a command starts, subscribes to every channel it advertises and
collects what comes: decoded signals and ``/sim/truth`` while a real-time Case 1 cut runs
(arriving as it goes: the first ones long before its last tick's, the simulated time after
each tick, the bus load of each wall second), while ``sim`` runs against node processes on a
private ZeroMQ proxy, and while a log is replayed (with its playback range). The channels
have the log's topics, schema names and schema texts, and the messages are the log's bytes.
A lockstep log is byte for byte the same with and without ``--live`` (paced over 2 s, a
client listening). Bad input is one line.

Each process test is bounded well under 30 s; they are wall-clock bound (marked wallclock).
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import select
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from scenario_files import shortened

pytest.importorskip("foxglove", reason="foxglove-sdk is not installed (pip install .[live])")
websockets = pytest.importorskip("websockets", reason="websockets is not installed (.[test])")

from bus_sim.live.address import LiveAddress, parse_live_address  # noqa: E402
from bus_sim.mcaplog.reader import McapFile  # noqa: E402
from hil_scenarios import shipped  # noqa: E402

BESS_HIL = [sys.executable, "-m", "bus_sim"]
ENV = dict(os.environ, PYTHONUNBUFFERED="1")
CASE1 = str(shipped("case1"))
URL = re.compile(r"live view on (ws://\S+)")
SUBPROTOCOL = "foxglove.sdk.v1"


# ------------------------------------------------------------------------------ the client
class Seen:
    """What a client got: server info, channels by topic, messages by topic, time stamps."""

    def __init__(self) -> None:
        self.info: dict = {}
        self.channels: dict[str, dict] = {}
        self.messages: dict[str, list[tuple[int, bytes]]] = {}
        self.times: list[int] = []
        self.times_at: list[float] = []  # when each time broadcast came (monotonic, s)
        self.first_at: dict[str, float] = {}
        self.arrived: dict[str, list[float]] = {}  # when each message came, by topic
        self.retried: list[str] = []  # topics subscribed again (see _collect)

    def records(self, topic: str) -> list[dict]:
        return [json.loads(data) for _, data in self.messages.get(topic, [])]

    def signal_topics(self, kind: str) -> list[str]:
        return sorted(t for t in self.messages if t.startswith(f"/signals/{kind}/"))


async def _collect(url: str, limit_s: float, on_message=None) -> Seen:
    """Connect, subscribe to every advertised channel, collect until the server closes."""
    seen = Seen()
    subscriptions: dict[int, str] = {}
    topics: dict[int, str] = {}  # channel id -> topic
    deadline = time.monotonic() + limit_s
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        while time.monotonic() < deadline:
            try:
                raw = await asyncio.wait_for(ws.recv(), deadline - time.monotonic())
            except (asyncio.TimeoutError, websockets.ConnectionClosed):
                break
            if isinstance(raw, str):
                msg = json.loads(raw)
                if msg["op"] == "serverInfo":
                    seen.info = msg
                elif msg["op"] == "advertise":
                    subs = []
                    for channel in msg["channels"]:
                        seen.channels[channel["topic"]] = channel
                        topics[channel["id"]] = channel["topic"]
                        sub = len(subscriptions) + 1
                        subscriptions[sub] = channel["topic"]
                        subs.append({"id": sub, "channelId": channel["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                elif msg["op"] == "status" and (
                    unknown := re.fullmatch(r"Unknown channel ID: (\d+)", msg["message"])
                ):
                    # the SDK can take a subscribe that follows its advertise at once for one
                    # of a channel it has not finished adding: subscribe again, as a client
                    # that gets this status should
                    cid = int(unknown.group(1))
                    if cid in topics:
                        await asyncio.sleep(0.02)
                        sub = len(subscriptions) + 1
                        subscriptions[sub] = topics[cid]
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": sub, "channelId": cid}]}))  # fmt: skip
                        seen.retried.append(topics[cid])
                continue
            if raw[0] == 1:  # message data: subscription id, log time, payload
                sub, log_time = struct.unpack_from("<IQ", raw, 1)
                topic = subscriptions[sub]
                seen.messages.setdefault(topic, []).append((log_time, bytes(raw[13:])))
                now = time.monotonic()
                seen.first_at.setdefault(topic, now)
                seen.arrived.setdefault(topic, []).append(now)
                if on_message is not None:
                    on_message(topic, log_time, bytes(raw[13:]))
            elif raw[0] == 2:  # time
                seen.times.append(struct.unpack_from("<Q", raw, 1)[0])
                seen.times_at.append(time.monotonic())
    return seen


def collect(url: str, limit_s: float = 25.0) -> Seen:
    return asyncio.run(_collect(url, limit_s))


def live_url(proc: subprocess.Popen, timeout_s: float = 20.0) -> tuple[str, list[str]]:
    """The URL a command prints on stderr (the lines before it returned too)."""
    assert proc.stderr is not None
    lines: list[str] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stderr], [], [], 0.1)
        if not ready:
            if proc.poll() is not None:
                break
            continue
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        found = URL.search(line)
        if found:
            return found.group(1), lines
    proc.kill()
    out, err = proc.communicate(timeout=10)
    raise AssertionError(f"no live view URL on stderr: {''.join(lines)}{err}{out}")


def _bess(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [*BESS_HIL, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV
    )


def _finish(proc: subprocess.Popen, timeout_s: float = 20.0) -> str:
    out, err = proc.communicate(timeout=timeout_s)
    assert proc.returncode == 0, out + err
    return out


def _log_channels(path: Path) -> dict[str, tuple[str, bytes]]:
    """topic -> (schema name, schema text) of an MCAP file's channels."""
    mf = McapFile(path)
    try:
        summary = mf.summary
        assert summary is not None
        return {
            c.topic: (summary.schemas[c.schema_id].name, bytes(summary.schemas[c.schema_id].data))
            for c in summary.channels.values()
            if c.schema_id
        }
    finally:
        mf.close()


def _log_payloads(path: Path, topic: str) -> list[tuple[int, bytes]]:
    mf = McapFile(path)
    try:
        return [
            (m.log_time, bytes(m.data)) for c, _, m in mf.messages(lambda c, s: c.topic == topic)
        ]
    finally:
        mf.close()


def _check_against_log(seen: Seen, log: Path) -> None:
    """The advertised channels are the log's (topics, schema names and texts); what came is
    the log's messages, byte for byte (a subset: the first ones may precede the client)."""
    channels = _log_channels(log)
    assert seen.channels, "nothing advertised"
    for topic, channel in seen.channels.items():
        assert topic in channels, topic
        name, text = channels[topic]
        assert channel["schemaName"] == name
        assert channel["schemaEncoding"] == "jsonschema"
        assert channel["schema"].encode() == text
        assert channel["encoding"] == "json"
    for topic in ("/sim/truth", *seen.signal_topics("Est")[:1]):
        logged = set(_log_payloads(log, topic))
        got = seen.messages[topic]
        assert got and set(got) <= logged, topic


def _check_decoded(seen: Seen, nodes=(1, 2, 3, 4)) -> None:
    truth = seen.records("/sim/truth")
    assert truth, f"no /sim/truth: {sorted(seen.messages)}"
    assert truth[-1]["node_ids"] == list(nodes)
    assert len(truth[-1]["soc"]) == len(nodes)
    for n in nodes:
        est = seen.records(f"/signals/Est/{n}")
        assert est, f"no Est of node {n}: {sorted(seen.messages)}"
        assert {"tick", "counter", "PowerEstimate", "SocEstimate"} <= set(est[-1])
    assert seen.times, "no time broadcast"


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture
def channel() -> Iterator[str]:
    """A ZeroMQ proxy of this test's own (a thread of this process) on a short ipc path."""
    from bus_sim.zmqbus import Broker

    directory = tempfile.mkdtemp(prefix="live-", dir="/tmp")
    try:
        with Broker(f"ipc://{directory}/bus") as broker:
            yield broker.channel
    finally:
        shutil.rmtree(directory, ignore_errors=True)


def _reap(*procs: subprocess.Popen) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)


# ------------------------------------------------------------------------------ the commands
@pytest.mark.wallclock
def test_run_live_streams_decoded_signals_and_truth_in_real_time(tmp_path):
    """A real-time Case 1 cut (80 ms cycle, 0.1 h: 37 ticks, 2.9 s): the client gets every
    node's Est, the truth, the bus load of each wall second and the time while the run goes,
    under the log's channels and bytes."""
    log = tmp_path / "rt.mcap"
    cycle_s = 0.08
    proc = _bess(
        "run", CASE1, "-q", "-o", str(log), "--realtime", "--cycle-ms", "80",
        "--duration-h", "0.1", "--live", "0", "--live-wait", "20",
    )  # fmt: skip
    try:
        url, _ = live_url(proc)
        assert re.fullmatch(r"ws://127\.0\.0\.1:\d+", url) and not url.endswith(":0")
        seen = collect(url)
        _finish(proc)
    finally:
        _reap(proc)
    _check_decoded(seen)
    _check_against_log(seen, log)
    ticks = [r["tick"] for r in seen.records("/sim/truth")]
    assert ticks == list(range(37))  # --live-wait: the run waited for the client's subscription
    assert seen.info["capabilities"] == ["time"]
    # it streams as the run goes, not at its end: the first Est and truth came while the run
    # still had most of its 36 periods to go (a server that held the messages until the run
    # ended would hand them all over at once, at its end)
    last_tick_at = seen.arrived["/sim/truth"][-1]  # (tick 36's truth: the run's last tick)
    went = 0.5 * 36 * cycle_s
    for topic in ("/sim/truth", "/signals/Est/1"):
        lead = last_tick_at - seen.first_at[topic]
        assert lead >= went, (topic, lead)
    truth_at = seen.arrived["/sim/truth"]
    assert truth_at[18] - truth_at[0] >= 0.5 * 18 * cycle_s  # (spread over the run)
    # the time after every tick (not only at the end), increasing, up to the last tick's
    assert seen.times == sorted(seen.times) and len(set(seen.times)) >= 20, seen.times
    assert seen.times_at[0] <= last_tick_at - went
    assert max(seen.times) == round(36 * 10 / 3600 * 3.6e12)  # the last tick's simulated time
    # the default bus in real time: its load per second of wall time (the layout's bus
    # panel; the first window's record comes with its channel, before the subscription)
    assert seen.records("/sim/bus/wall") and "load" in seen.records("/sim/bus/wall")[0]


@pytest.mark.wallclock
def test_sim_live_streams_a_run_against_node_processes(tmp_path, channel):
    """``sim --live`` in lockstep paced with --time-scale (a tick every 50 ms) against four
    ``bess-hil node`` processes on a private ZeroMQ proxy."""
    path = shortened("case1", tmp_path, 0.1, "simlive")
    log = tmp_path / "sim.mcap"
    procs = []
    try:
        for nid in (1, 2, 3, 4):
            with open(tmp_path / f"n{nid}.err", "w") as err:
                procs.append(subprocess.Popen(
                    [*BESS_HIL, "node", "--node-id", str(nid), str(path), "-i", "zmq", "-c",
                     channel], stdout=subprocess.DEVNULL, stderr=err, env=ENV,
                ))  # fmt: skip
        sim = _bess(
            "sim", str(path), "-i", "zmq", "-c", channel, "-q", "-o", str(log),
            "--startup-timeout", "20", "--live", "127.0.0.1:0", "--time-scale", "200",
            "--live-wait", "20",
        )  # fmt: skip
        procs.append(sim)
        url, _ = live_url(sim)
        seen = collect(url)
        _finish(sim, 25)
    finally:
        _reap(*procs)
    _check_decoded(seen)
    _check_against_log(seen, log)
    assert [r["tick"] for r in seen.records("/sim/truth")] == list(range(37))


def _lockstep_log(tmp_path: Path, hours: float = 0.1) -> Path:
    log = tmp_path / f"lockstep_{hours:g}.mcap"
    subprocess.run(
        [*BESS_HIL, "run", CASE1, "-q", "-o", str(log), "--duration-h", str(hours)],
        check=True, capture_output=True, env=ENV, timeout=60,
    )  # fmt: skip
    return log


@pytest.mark.wallclock
def test_replay_live_serves_the_log_with_its_playback_range(tmp_path):
    """``replay --live`` (x100: 3.6 s) serves every topic of the log with the stored bytes,
    announces the played part as its playback range and offers playback control."""
    log = _lockstep_log(tmp_path)
    proc = _bess("replay", str(log), "--speed", "100", "--start", "50", "-q", "--live", "0",
                 "--live-wait", "20")  # fmt: skip
    try:
        url, _ = live_url(proc)
        seen = collect(url)
        _finish(proc)
    finally:
        _reap(proc)
    _check_decoded(seen)
    _check_against_log(seen, log)
    frames = _log_payloads(log, "/can/bess0")
    first = frames[0][0]
    mf = McapFile(log)
    assert mf.summary is not None and mf.summary.statistics is not None
    end = mf.summary.statistics.message_end_time
    mf.close()
    start = seen.info["dataStartTime"]
    assert start["sec"] * 10**9 + start["nsec"] == first + 50 * 10**9
    stop = seen.info["dataEndTime"]
    assert stop["sec"] * 10**9 + stop["nsec"] == end
    assert "playbackControl" in seen.info["capabilities"]
    # nothing before --start was served
    assert min(t for t, _ in seen.messages["/sim/truth"]) >= first + 50 * 10**9


@pytest.mark.wallclock
def test_replay_live_of_another_format_serves_frames_and_decoded_signals(tmp_path):
    """A log of another format (ASC, from ``bess-hil export``) is served as a run log holds
    it: ``/can/<channel>`` frames and their signals decoded with the DBC, the log's schemas."""
    from bus_sim.logs.runlog import signal_schema
    from bus_sim.mcaplog.schema import CAN_FRAME_SCHEMA

    log = _lockstep_log(tmp_path)
    asc = tmp_path / "log.asc"
    subprocess.run([*BESS_HIL, "export", str(log), str(asc)], check=True, capture_output=True,
                   env=ENV, timeout=60)  # fmt: skip
    proc = _bess("replay", str(asc), "--speed", "100", "-q", "--live", "0", "--live-wait", "20")
    try:
        url, _ = live_url(proc)
        seen = collect(url)
        _finish(proc)
    finally:
        _reap(proc)
    (can_topic,) = [t for t in seen.channels if t.startswith("/can/")]
    assert seen.channels[can_topic]["schemaName"] == "bess_hil.CanFrame"
    assert json.loads(seen.channels[can_topic]["schema"]) == CAN_FRAME_SCHEMA
    assert len(seen.messages[can_topic]) == 513  # --live-wait: from the first frame on
    est = seen.channels["/signals/Est/3"]
    assert est["schemaName"] == "bess_hil.signals.Est"
    assert json.loads(est["schema"]) == signal_schema("Est")
    # the first messages of a channel made on the way may precede the client's subscription
    assert len(seen.records("/signals/Est/3")) >= 30
    assert seen.records("/signals/Est/3")[-1]["tick"] == 36


@pytest.mark.wallclock
def test_a_lockstep_log_is_byte_identical_with_live_paced_and_a_client(tmp_path):
    """The same Case 1 cut flat out without --live, and paced (--time-scale 900: 11 ms a
    tick, 2 s in all, so a chunk closed by its wall-clock age, 1 s, would show) with --live
    and a client subscribed to everything: the same file, byte for byte."""
    plain = tmp_path / "plain.mcap"
    subprocess.run(
        [*BESS_HIL, "run", CASE1, "-q", "-o", str(plain), "--duration-h", "0.5"],
        check=True, capture_output=True, env=ENV, timeout=60,
    )  # fmt: skip
    live = tmp_path / "live.mcap"
    proc = _bess(
        "run", CASE1, "-q", "-o", str(live), "--duration-h", "0.5", "--live", "0",
        "--time-scale", "900", "--live-wait", "20",
    )  # fmt: skip
    try:
        url, _ = live_url(proc)
        started = time.monotonic()
        seen = collect(url)
        paced_s = time.monotonic() - started
        out = _finish(proc)
    finally:
        _reap(proc)
    assert len(seen.records("/sim/truth")) == 181, "the client missed some"
    assert paced_s >= 180 * 10 / 900 * 0.9, paced_s  # paced: 180 periods / 900
    assert plain.read_bytes() == live.read_bytes()
    assert "181 ticks" in out


# ------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--live", "99999"], "port 99999 is outside 0..65535"),
        (["--live", "host:"], "is not a number"),
        (["--live", "::1:80"], "an IPv6 host in brackets"),
        (["--time-scale", "100"], "only a --realtime run has a wall clock (or a --live"),
        (["--live-tls-cert", "x.pem"], "--live-tls-cert/--live-tls-key: only with --live"),
        (["--live-wait", "5"], "--live-wait 5: only with --live"),
        (["--live", "0", "--live-wait", "0"], "argument --live-wait"),
        (["--live", "0", "--live-tls-key", "k.pem"], "give --live-tls-cert and --live-tls-key"),
        (["--live", "0", "--live-tls-cert", "/nonexistent.pem", "--live-tls-key", "k"],
         "--live-tls-cert /nonexistent.pem: cannot read"),
        (["--live", "0", "--time-scale", "0.001"], "a paced tick takes at most 3600 s"),
        (["--processes", "--live", "0", "--time-scale", "0.5"], "the node processes stop after"),
    ],
)  # fmt: skip
def test_bad_live_options_are_one_line(tmp_path, args, message):
    proc = subprocess.run(
        [*BESS_HIL, "run", CASE1, "-q", "-o", str(tmp_path / "x.mcap"), *args],
        capture_output=True, text=True, env=ENV, timeout=30,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_another_host_is_warned_about_and_a_port_taken_is_one_line(tmp_path):
    """A host that is not loopback: a warning first (here it cannot even be bound: a
    documentation address, no traffic sent); a port in use: one line."""
    proc = subprocess.run(
        [*BESS_HIL, "run", CASE1, "-q", "-o", str(tmp_path / "x.mcap"), "--live", "192.0.2.1:0"],
        capture_output=True, text=True, env=ENV, timeout=30,
    )  # fmt: skip
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 2, proc.stderr
    assert "warning: --live 192.0.2.1:0" in lines[0] and "--live-tls-cert" in lines[0]
    assert "cannot start the live view" in lines[1]
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = subprocess.run(
            [*BESS_HIL, "replay", str(tmp_path / "none.mcap"), "--live", str(port)],
            capture_output=True, text=True, env=ENV, timeout=30,
        )  # fmt: skip
    assert proc.returncode == 2 and "no such file" in proc.stderr  # the log is checked first
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = subprocess.run(
            [*BESS_HIL, "run", CASE1, "-q", "-o", str(tmp_path / "x.mcap"), "--live", str(port)],
            capture_output=True, text=True, env=ENV, timeout=30,
        )  # fmt: skip
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert f"--live 127.0.0.1:{port}: cannot start the live view" in lines[0]


# ------------------------------------------------------------------------------ the pieces
def test_live_addresses():
    assert parse_live_address("8765") == LiveAddress("127.0.0.1", 8765)
    assert parse_live_address("0") == LiveAddress("127.0.0.1", 0)
    assert parse_live_address("localhost:1") == LiveAddress("localhost", 1)
    assert parse_live_address("[::1]:9") == LiveAddress("::1", 9)
    assert parse_live_address("[::1]:9").url() == "ws://[::1]:9"
    assert parse_live_address("127.0.0.5:9").loopback
    assert parse_live_address("[::1]:9").loopback
    assert not parse_live_address("0.0.0.0:9").loopback
    assert not parse_live_address("example.org:9").loopback


def test_the_pacer_sleeps_between_ticks_only_up_to_the_scale():
    """Tick k + 1 is due (k + 1) periods / S after tick 0; a slow run is not waited for."""
    from bus_sim.live.pacing import LivePacer

    class Server:
        def __init__(self):
            self.times = []

        def time(self, ns, force=False):
            self.times.append(ns)

    now = [100.0]
    slept = []

    def sleep(s):
        slept.append(s)
        now[0] += s

    pacer = LivePacer(None, Server(), period_s=10.0, time_scale=100.0, sleep=sleep,
                      clock=lambda: now[0])  # fmt: skip
    for k in range(4):
        now[0] += 0.02  # the tick's own work
        pacer.update(k * 10 / 3600, 0)
    assert slept == pytest.approx([0.1, 0.08, 0.08, 0.08])  # tick 0: from its end
    now[0] += 1.0  # a slow tick: no sleep, the next one is due at once
    pacer.update(4 * 10 / 3600, 0)
    assert len(slept) == 4
    assert pacer.server.times[-1] == round(4 * 10 / 3600 * 3.6e12)


def test_a_server_does_nothing_for_a_channel_nobody_listens_to():
    """No client: no message reaches the SDK's channel; the tap is handed the log's channels."""
    from bus_sim.live.server import LiveServer
    from bus_sim.mcaplog import McapLog

    server = LiveServer(LiveAddress("127.0.0.1", 0), name="test")
    try:
        import io

        log = McapLog(io.BytesIO(), tap=server)
        cid = log.add_channel("/x", "test.X", {"type": "object", "title": "test.X"})
        calls = []

        class Spy:
            def __init__(self, base):
                self.base = base

            def log(self, *a):
                calls.append(a)

            def close(self):
                self.base.close()

        server._channels[cid] = Spy(server._channels[cid])
        for k in range(100):
            log.write_json(cid, {"k": k}, k)
        log.close()
        assert calls == [] and not server.listened
    finally:
        server.stop()


def test_the_layout_plots_topics_and_fields_of_the_run_log():
    """Every path of docs/foxglove/bess_hil_layout.json is a topic of a Case 1 run log (or
    /node/state of an event-triggered one, /sim/bus/wall of a real-time one) and a field of
    its schema; the bus-load panel plots the lockstep slots and the wall-time windows; every
    panel is placed."""
    from bus_sim.cli.live_opts import LAYOUT
    from bus_sim.logs import runlog

    layout = json.loads((Path(__file__).parents[1] / LAYOUT).read_text(encoding="utf-8"))
    schemas = {
        runlog.TRUTH_TOPIC: runlog.TRUTH_SCHEMA,
        runlog.EVENTS_TOPIC: runlog.EVENT_SCHEMA,
        runlog.BUS_TOPIC: runlog.BUS_SCHEMA,
        runlog.BUS_WALL_TOPIC: runlog.BUS_WALL_SCHEMA,
        runlog.STATE_TOPIC: runlog.STATE_SCHEMA,
    }
    for kind in ("Est", "Cmd", "Diag", "Heartbeat", "Meas"):
        for n in (1, 2, 3, 4):
            schemas[runlog.signal_topic(kind, n)] = runlog.signal_schema(kind)
    paths = []
    for panel in layout["configById"].values():
        paths += [p["value"] for p in panel.get("paths", [])]
        if "topicPath" in panel:
            assert panel["topicPath"] in schemas
    assert len(paths) > 30
    for value in paths:
        topic, _, field = value.partition(".")
        assert topic in schemas, value
        assert field.split("[")[0] in schemas[topic]["properties"], value
    # a real-time run on the simulated bus logs its load per wall second, not per slot
    bus = [p["value"] for p in layout["configById"]["Plot!bus"]["paths"]]
    assert bus == ["/sim/bus.load", "/sim/bus.offered", "/sim/bus/wall.load"]

    def placed(node):
        return [node] if isinstance(node, str) else placed(node["first"]) + placed(node["second"])

    assert sorted(placed(layout["layout"])) == sorted(layout["configById"])


def test_play_and_pause_hold_the_replay_feed():
    """Foxglove's pause holds the feed's pacing, play goes on where it was (the time paused
    is not made up for), a new speed is taken up from there."""
    from types import SimpleNamespace

    from foxglove.websocket import PlaybackCommand

    from bus_sim.live.replay_feed import ReplayFeed

    now = [10.0]
    feed = ReplayFeed("x.mcap", speed=1.0, clock=lambda: now[0])
    feed._pace(0)  # the first message: wall 10.0 is log time 0
    pause = SimpleNamespace(playback_command=PlaybackCommand.Pause, playback_speed=1.0,
                            request_id="a")  # fmt: skip
    feed._on_playback(pause)
    assert feed._paused
    now[0] += 5.0
    play = SimpleNamespace(playback_command=PlaybackCommand.Play, playback_speed=2.0,
                           request_id="b")  # fmt: skip
    feed._on_playback(play)
    assert not feed._paused and feed.speed == 2.0
    # from here (wall 15, log time 0) at x2: log time 1 s is due at wall 15.5
    assert feed._wall0 == 15.0 and feed._t0 == 0
