"""bess-hil replay: timing scaled by --speed, every frame in order, filters, loops, errors."""

from __future__ import annotations

import itertools
import time

import can
import pytest

from bus_sim.cli import main
from bus_sim.mcaplog import McapWriter
from bus_sim.tools.replay import ReplayOptionError, replay
from dbc.errors import BusError, LogFileError

_channel_numbers = itertools.count()


def unique_channel() -> str:
    return f"replay-test-{next(_channel_numbers)}"


def two_second_log(n: int = 101, t0: float = 1_700_000_000.0) -> list[can.Message]:
    """Frames every 20 ms over 2 s, each numbered in its data."""
    return [
        can.Message(timestamp=t0 + 2.0 * i / (n - 1), arbitration_id=0x180 + i % 8 + 1,
                    is_extended_id=False, data=i.to_bytes(4, "little"), channel="can0")
        for i in range(n)
    ]  # fmt: skip


def write_mcap(path, frames) -> None:
    with McapWriter(path) as writer:
        for msg in frames:
            writer.on_message_received(msg)


def drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(timeout=0)) is not None:
        out.append(msg)
    return out


def _replay_at_speed_10(tmp_path):
    frames = two_second_log()
    write_mcap(tmp_path / "two.mcap", frames)
    channel = unique_channel()
    with (
        can.Bus(interface="virtual", channel=channel) as tx,
        can.Bus(interface="virtual", channel=channel) as rx,
    ):
        t = time.perf_counter()
        result = replay(tx, tmp_path / "two.mcap", speed=10)
        elapsed = time.perf_counter() - t
        got = drain(rx)
    return frames, result, got, elapsed


def test_speed_10_of_a_2s_log_delivers_every_frame_in_order(tmp_path):
    # the schedule itself (deadlines, never early) is checked on a fake clock below; the wall
    # time of a real replay is a wallclock test
    frames, result, got, _ = _replay_at_speed_10(tmp_path)
    assert result.frames_sent == len(frames)
    assert result.log_time_reached == pytest.approx(2.0)
    assert [int.from_bytes(m.data, "little") for m in got] == list(range(len(frames)))
    assert [m.arbitration_id for m in got] == [m.arbitration_id for m in frames]


@pytest.mark.wallclock
def test_speed_10_of_a_2s_log_takes_about_0_2s(tmp_path):
    frames, result, got, elapsed = _replay_at_speed_10(tmp_path)
    # deadline-based: never early (the last frame is due at 0.2 s), late only by scheduling noise
    assert 0.195 <= elapsed < 0.2 + 0.4
    assert len(got) == result.frames_sent == len(frames)


def _cli_replay_at_speed_10(tmp_path):
    frames = two_second_log()
    write_mcap(tmp_path / "two.mcap", frames)
    channel = unique_channel()
    with can.Bus(interface="virtual", channel=channel) as rx:
        t = time.perf_counter()
        code = main(["replay", str(tmp_path / "two.mcap"), "-i", "virtual", "-c", channel,
                     "--speed", "10"])  # fmt: skip
        elapsed = time.perf_counter() - t
        got = drain(rx)
    return frames, code, got, elapsed


def test_cli_replay_at_speed_10(tmp_path, capsys):
    frames, code, got, _ = _cli_replay_at_speed_10(tmp_path)
    assert code == 0
    assert [int.from_bytes(m.data, "little") for m in got] == list(range(len(frames)))
    assert f"{len(frames)} frames sent" in capsys.readouterr().err


@pytest.mark.wallclock
def test_cli_replay_at_speed_10_takes_about_0_2s(tmp_path):
    frames, code, got, elapsed = _cli_replay_at_speed_10(tmp_path)
    assert code == 0 and len(got) == len(frames)
    assert 0.195 <= elapsed < 0.2 + 0.6


class FakeClock:
    """A clock that advances only by sleeping and by a fixed cost per send."""

    def __init__(self) -> None:
        self.now = 0.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds


class RecordingBus:
    def __init__(self, clock: FakeClock | None = None, send_cost: float = 0.0, channel=None):
        self.clock = clock
        self.send_cost = send_cost
        self.sent: list[tuple[float, can.Message]] = []
        self.channel = channel

    def send(self, msg, timeout=None):
        now = self.clock.now if self.clock else 0.0
        self.sent.append((now, msg))
        if self.clock:
            self.clock.now += self.send_cost


def test_schedule_is_deadline_based_not_accumulated_sleeps():
    clock = FakeClock()
    bus = RecordingBus(clock, send_cost=0.004)  # every send takes 4 ms
    frames = [can.Message(timestamp=10 + 0.01 * i, arbitration_id=i) for i in range(50)]
    replay(bus, frames, speed=2.0, clock=clock, sleep=clock.sleep)
    send_times = [t for t, _ in bus.sent]
    # frame k is due at 5 ms * k after the first; a 4 ms send never pushes later frames back
    for k, t in enumerate(send_times):
        assert t == pytest.approx(0.005 * k, abs=1e-9)


def test_max_speed_does_not_sleep():
    clock = FakeClock()
    bus = RecordingBus(clock)
    frames = [can.Message(timestamp=i * 10.0, arbitration_id=i) for i in range(5)]
    result = replay(bus, frames, max_speed=True, clock=clock, sleep=clock.sleep)
    assert clock.sleeps == []
    assert result.frames_sent == 5


def test_filters_start_stop_loops_error_frames_and_channel_map():
    frames = [
        can.Message(timestamp=0.0, arbitration_id=0x181, channel="can0"),
        can.Message(timestamp=0.5, arbitration_id=0x201, channel="can1"),
        can.Message(timestamp=1.0, arbitration_id=0x182, channel="can0"),
        can.Message(timestamp=1.5, arbitration_id=0x080, channel="can0", is_error_frame=True),
        can.Message(timestamp=2.0, arbitration_id=0x281, channel="can1"),
        can.Message(timestamp=3.0, arbitration_id=0x183, channel="can0"),
    ]
    bus = RecordingBus()
    replay(bus, frames, max_speed=True, id_filters=[(0x180, 0x780)])
    assert [m.arbitration_id for _, m in bus.sent] == [0x181, 0x182, 0x183]

    bus = RecordingBus()
    replay(bus, frames, max_speed=True, start=0.5, stop=2.0)
    assert [m.arbitration_id for _, m in bus.sent] == [0x201, 0x182, 0x281]

    bus = RecordingBus()
    result = replay(bus, frames, max_speed=True, loops=3, error_frames=True)
    assert len(bus.sent) == 3 * len(frames)
    assert result.loops_done == 3

    a, b = RecordingBus(channel="vcan7"), RecordingBus(channel="vcan8")
    result = replay({"can1": a, "can0": b}, frames, max_speed=True)
    assert [m.arbitration_id for _, m in a.sent] == [0x201, 0x281]
    assert {m.channel for _, m in a.sent} == {"vcan7"}
    assert [m.arbitration_id for _, m in b.sent] == [0x181, 0x182, 0x183]
    assert frames[1].channel == "can1"  # the log's messages are not changed
    assert result.frames_skipped == 1  # the error frame

    bus = RecordingBus()
    replay({"can9": bus}, frames, max_speed=True)
    assert bus.sent == []


def test_progress_is_reported_on_long_runs():
    clock = FakeClock()
    bus = RecordingBus(clock)
    frames = [can.Message(timestamp=0.1 * i, arbitration_id=1) for i in range(101)]
    reports = []
    replay(bus, frames, clock=clock, sleep=clock.sleep,
           progress=lambda r: reports.append((r.frames_sent, r.log_time_reached)))  # fmt: skip
    assert 8 <= len(reports) <= 11  # about once a second over 10 s
    assert reports == sorted(reports)


@pytest.mark.parametrize("fmt", [".blf", ".asc", ".log", ".trc", ".csv"])
def test_reads_every_format_python_can_writes(tmp_path, fmt):
    frames = two_second_log(20)
    path = tmp_path / f"log{fmt}"
    with can.Logger(path) as writer:
        for msg in frames:
            writer.on_message_received(msg)
    bus = RecordingBus()
    result = replay(bus, path, max_speed=True)
    assert result.frames_sent == len(frames)
    assert [bytes(m.data) for _, m in bus.sent] == [bytes(m.data) for m in frames]


def test_truncated_mcap_replays_what_is_there_and_warns(tmp_path, capsys):
    frames = two_second_log(3000)
    with McapWriter(tmp_path / "full.mcap", chunk_size=16 * 1024) as writer:
        for msg in frames:
            writer.on_message_received(msg)
    data = (tmp_path / "full.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    bus = RecordingBus()
    result = replay(bus, tmp_path / "cut.mcap", max_speed=True)
    assert result.truncated
    assert 0 < result.frames_sent < len(frames)
    channel = unique_channel()
    code = main(["replay", str(tmp_path / "cut.mcap"), "-i", "virtual", "-c", channel, "--max"])
    err = capsys.readouterr().err
    assert code == 0
    assert "truncated" in err


@pytest.mark.parametrize(
    "args, message",
    [
        (["--speed", "0.01"], "--speed"),
        (["--speed", "2000"], "--speed"),
        (["--speed", "fast"], "--speed"),
        (["--loop", "0"], "--loop"),
        (["--id-filter", "0xZZ"], "--id-filter"),
        (["--map", "can0"], "--map"),
        (["-i", "no_such_interface"], "no_such_interface"),
    ],
)
def test_bad_options_are_one_line_errors(tmp_path, capsys, args, message):
    write_mcap(tmp_path / "x.mcap", two_second_log(5))
    code = main(["replay", str(tmp_path / "x.mcap"), "-c", unique_channel(), *args])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("bess-hil: error:")
    assert message in err


@pytest.mark.parametrize(
    "content, name, message",
    [
        (None, "missing.mcap", "no such file"),
        (b"hello", "bogus.mcap", "not an MCAP file"),
        (b"hello", "bogus.xyz", "unknown log format"),
        (b"LOGG" + bytes(100), "bogus.blf", "cannot read"),
    ],
)
def test_bad_logs_are_one_line_errors(tmp_path, capsys, content, name, message):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    code = main(["replay", str(path), "-c", unique_channel()])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and str(path) in err
    assert message in err


def test_core_errors_are_typed(tmp_path):
    with pytest.raises(ReplayOptionError):
        replay(RecordingBus(), [], speed=5000)
    with pytest.raises(LogFileError):
        replay(RecordingBus(), tmp_path / "nothing.blf")

    class FailingBus(RecordingBus):
        def send(self, msg, timeout=None):
            raise can.CanOperationError("bus off")

    with pytest.raises(BusError, match="bus off"):
        replay(FailingBus(), [can.Message(arbitration_id=0x123)], max_speed=True)
