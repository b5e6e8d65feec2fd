"""Replay of recorded CAN frames onto a python-can bus, with the original timing scaled.

The core is :func:`replay`, which takes an already open bus (or one bus per log channel) and
a log (a path in any format python-can reads, our MCAP included, or any iterable of
:class:`can.Message`). Timing is deadline based: frame k is sent at
``t_wall0 + (t_k - t_0) / speed``, where ``t_0`` is the timestamp of the first frame sent and
``t_wall0`` the wall time it was sent, so sleeping late never accumulates into drift.

Choices (documented for the command line too):

- ``start``/``stop`` are seconds of log time counted from the first frame of the log.
- ``id_filters`` are ``(can_id, mask)`` pairs as in python-can: a frame passes if
  ``arbitration_id & mask == can_id & mask`` for any pair.
- ``channel_map`` maps log channels (``str(msg.channel)``, ``"can0"`` when a frame has none) to
  buses; when given, frames of unmapped channels are not sent.
- Error frames are not sent unless ``error_frames`` is true (as python-can's player does).
- Each loop restarts the timing at the first frame of the log; ``loops=None`` loops forever.
"""

from __future__ import annotations

import copy
import os
import sys
import time
from collections.abc import Callable, Generator, Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import can

from bus_sim.optional import require_for_log
from dbc.errors import BessHilError, BusError, LogFileError

#: Bounds of the speed factor.
MIN_SPEED = 0.1
MAX_SPEED = 1000.0

#: Channel name of frames that have none (as in the MCAP topic).
DEFAULT_CHANNEL = "can0"


class ReplayOptionError(BessHilError, ValueError):
    """An option of a replay or export is out of range or malformed."""


@dataclass
class ReplayResult:
    """What a replay did."""

    frames_sent: int = 0
    frames_skipped: int = 0  # filtered out (ids, channels, error frames)
    loops_done: int = 0
    log_time_reached: float = 0.0  # seconds since the first frame of the log
    wall_seconds: float = 0.0
    truncated: bool = False  # the log ended early (MCAP written by a killed process, ...)
    problem: str | None = None


# --------------------------------------------------------------------------------------------
# Logs
# --------------------------------------------------------------------------------------------


def _readable_suffixes() -> list[str]:
    from can.io.player import MESSAGE_READERS, _update_reader_plugins

    _update_reader_plugins()
    return sorted(MESSAGE_READERS)


def open_log(path: str | os.PathLike[str]) -> Any:
    """Open a log with python-can's :func:`can.LogReader` (our MCAP plugin included).

    Raises :class:`LogFileError` with a one-line message for a missing, unreadable or
    unknown-format file.
    """
    name = os.fspath(path)
    if not os.path.exists(name):
        raise LogFileError(f"{name}: no such file")
    if os.path.isdir(name):
        raise LogFileError(f"{name}: is a directory, not a log file")
    require_for_log(name, "read")
    try:
        return can.LogReader(name)
    except LogFileError:
        raise
    except ValueError as exc:
        if "unknown log format" in str(exc):
            raise LogFileError(
                f"{name}: unknown log format (readable: {', '.join(_readable_suffixes())})"
            ) from None
        raise LogFileError(f"{name}: cannot read: {_one_line(exc)}") from None
    except Exception as exc:  # noqa: BLE001 - any reader failure is a bad log file
        raise LogFileError(f"{name}: cannot read: {_one_line(exc)}") from None


def no_frames_error(path: str, problem: str | None) -> LogFileError:
    """The one-line error for a log cut before its first frame."""
    return LogFileError(f"{path}: truncated ({problem or 'no footer'}) before its first frame")


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) < 200 else text[:197] + "..."


def iter_log(
    path: str | os.PathLike[str], status: ReplayResult | None = None
) -> Generator[can.Message, None, None]:
    """The frames of a log file; read errors become :class:`LogFileError`.

    A truncated MCAP file ends early; ``status.truncated``/``status.problem`` tell (when given).
    """
    name = os.fspath(path)
    reader = open_log(name)
    try:
        try:
            yield from reader
        except LogFileError:
            raise
        except Exception as exc:  # noqa: BLE001 - a reader failing mid-file
            raise LogFileError(f"{name}: cannot read: {_one_line(exc)}") from None
        if status is not None and getattr(reader, "truncated", False):
            status.truncated = True
            status.problem = getattr(reader, "problem", None) or "truncated"
    finally:
        try:
            reader.stop()
        except Exception:  # noqa: BLE001 - already closed
            pass


# --------------------------------------------------------------------------------------------
# Option parsing helpers (shared by the command lines)
# --------------------------------------------------------------------------------------------


def parse_speed(text: str | float) -> float:
    try:
        speed = float(text)
    except (TypeError, ValueError):
        raise ReplayOptionError(f"--speed: not a number: {text!r}") from None
    if not MIN_SPEED <= speed <= MAX_SPEED:
        raise ReplayOptionError(f"--speed: {speed:g} is outside {MIN_SPEED:g} .. {MAX_SPEED:g}")
    return speed


def parse_loops(text: str | int | None) -> int | None:
    """``N`` (>= 1) or ``forever`` (``None``)."""
    if text is None:
        return 1
    if isinstance(text, str) and text.strip().lower() in ("forever", "inf", "infinite"):
        return None
    try:
        loops = int(text)
    except (TypeError, ValueError):
        raise ReplayOptionError(f"--loop: expected a count or 'forever', got {text!r}") from None
    if loops < 1:
        raise ReplayOptionError(f"--loop: {loops} is not a positive count")
    return loops


def parse_id_filters(items: Iterable[str]) -> list[tuple[int, int]]:
    """``ID`` or ``ID:MASK`` (decimal or 0x hex), comma-separated or repeated."""
    filters = []
    for item in items:
        for part in item.split(","):
            part = part.strip()
            if not part:
                continue
            text_id, _, text_mask = part.partition(":")
            try:
                can_id = int(text_id, 0)
                mask = int(text_mask, 0) if text_mask else 0x1FFFFFFF
            except ValueError:
                raise ReplayOptionError(
                    f"--id-filter: {part!r} is not ID or ID:MASK (e.g. 0x181 or 0x180:0x780)"
                ) from None
            if not (0 <= can_id <= 0x1FFFFFFF and 0 <= mask <= 0x1FFFFFFF):
                raise ReplayOptionError(f"--id-filter: {part!r} is out of the 29-bit range")
            filters.append((can_id, mask))
    return filters


def parse_channel_map(items: Iterable[str]) -> dict[str, str]:
    """``LOG=BUS`` pairs: frames of log channel LOG go to bus channel BUS."""
    mapping: dict[str, str] = {}
    for item in items:
        for part in item.split(","):
            part = part.strip()
            if not part:
                continue
            old, sep, new = part.partition("=")
            if not sep or not old.strip() or not new.strip():
                raise ReplayOptionError(f"--map: {part!r} is not LOG_CHANNEL=BUS_CHANNEL")
            mapping[old.strip()] = new.strip()
    return mapping


# --------------------------------------------------------------------------------------------
# The replay
# --------------------------------------------------------------------------------------------


def _channel_key(msg: can.Message) -> str:
    return DEFAULT_CHANNEL if msg.channel is None or msg.channel == "" else str(msg.channel)


def replay(
    bus: can.BusABC | Mapping[str, can.BusABC],
    log: str | os.PathLike[str] | Iterable[can.Message] | Callable[[], Iterable[can.Message]],
    *,
    speed: float = 1.0,
    max_speed: bool = False,
    loops: int | None = 1,
    id_filters: Iterable[tuple[int, int]] | None = None,
    start: float | None = None,
    stop: float | None = None,
    error_frames: bool = False,
    progress: Callable[[ReplayResult], None] | None = None,
    progress_interval: float = 1.0,
    clock: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
) -> ReplayResult:
    """Send the frames of ``log`` on ``bus`` with their recorded timing divided by ``speed``.

    :param bus: one bus for every frame, or ``{log channel: bus}`` (frames of other channels
        are skipped; a sent frame's ``channel`` becomes the bus's channel name).
    :param log: a log file path, a list of messages, or a callable returning a fresh iterable
        (needed for ``loops`` > 1 with a one-shot iterator).
    :param max_speed: ignore the timing and send as fast as the bus takes them.
    :param loops: how many times to play the log; ``None`` for ever (stop with Ctrl-C).
    :param progress: called about every ``progress_interval`` s of wall time with the result
        so far.
    :returns: a :class:`ReplayResult`.
    """
    if not max_speed:
        speed = parse_speed(speed)
    if loops is not None and loops < 1:
        raise ReplayOptionError(f"loops: {loops} is not a positive count")
    if start is not None and stop is not None and stop < start:
        raise ReplayOptionError(f"--stop {stop:g} is before --start {start:g}")
    filters = list(id_filters or [])
    routes: dict[str, can.BusABC] | None
    if isinstance(bus, Mapping):
        routes = dict(bus)
        names = {key: _bus_channel_name(b, key) for key, b in routes.items()}
        single = None
    else:
        routes = None
        names = {}
        single = bus
    result = ReplayResult()
    player = _Player(
        result=result,
        single=single,
        routes=routes,
        names=names,
        speed=None if max_speed else speed,
        filters=filters,
        start=start,
        stop=stop,
        error_frames=error_frames,
        progress=progress,
        progress_interval=progress_interval,
        clock=clock,
        sleep=sleep,
    )
    loop = 0
    while loops is None or loop < loops:
        frames = iter(_frames(log, result))
        try:
            seen_any = player.play(frames)
        finally:
            close = getattr(frames, "close", None)
            if close is not None:
                close()
        loop += 1
        result.loops_done = loop
        if not seen_any or result.truncated:  # empty log, or nothing more to read
            break
    result.wall_seconds = clock() - player.wall_start
    return result


@dataclass
class _Player:
    result: ReplayResult
    single: can.BusABC | None
    routes: dict[str, can.BusABC] | None
    names: dict[str, Any]
    speed: float | None  # None: as fast as possible
    filters: list[tuple[int, int]]
    start: float | None
    stop: float | None
    error_frames: bool
    progress: Callable[[ReplayResult], None] | None
    progress_interval: float
    clock: Callable[[], float]
    sleep: Callable[[float], None]

    def __post_init__(self) -> None:
        self.wall_start = self.clock()
        self.next_progress = self.wall_start + self.progress_interval

    def play(self, frames: Iterator[can.Message]) -> bool:
        """One pass over the log; returns whether it held any frame."""
        result = self.result
        clock = self.clock
        speed = self.speed
        filters = self.filters
        log_t0: float | None = None  # first frame of the log
        play_t0: float | None = None  # log time of the first frame sent in this pass
        wall_t0 = 0.0
        for msg in frames:
            ts = msg.timestamp
            if log_t0 is None:
                log_t0 = ts
            rel = ts - log_t0
            if self.start is not None and rel < self.start:
                continue
            if self.stop is not None and rel > self.stop:
                break
            if msg.is_error_frame and not self.error_frames:
                result.frames_skipped += 1
                continue
            if filters and not any(
                (msg.arbitration_id & mask) == (can_id & mask) for can_id, mask in filters
            ):
                result.frames_skipped += 1
                continue
            if self.routes is None:
                target = self.single
                assert target is not None  # replay() gives the player one bus or a table
            else:
                key = _channel_key(msg)
                target = self.routes.get(key)
                if target is None:
                    result.frames_skipped += 1
                    continue
                msg = copy.copy(msg)
                msg.channel = self.names[key]
            if speed is not None:
                if play_t0 is None:
                    play_t0 = ts
                    wall_t0 = clock()
                else:
                    delay = wall_t0 + (ts - play_t0) / speed - clock()
                    if delay > 0:
                        self.sleep(delay)
            try:
                target.send(msg)
            except can.CanError as exc:
                raise BusError(
                    f"cannot send frame 0x{msg.arbitration_id:X}: {_one_line(exc)}"
                ) from None
            result.frames_sent += 1
            result.log_time_reached = rel
            if self.progress is not None:
                now = clock()
                if now >= self.next_progress:
                    self.next_progress = now + self.progress_interval
                    result.wall_seconds = now - self.wall_start
                    self.progress(result)
        return log_t0 is not None


def _bus_channel_name(bus: can.BusABC, fallback: str) -> Any:
    name = getattr(bus, "channel", None)
    return fallback if name is None else name


def _frames(log: Any, status: ReplayResult) -> Iterable[can.Message]:
    if isinstance(log, (str, os.PathLike)):
        return iter_log(log, status)
    if callable(log):
        return log()
    return log


def print_progress(result: ReplayResult, speed_text: str, file: Any = None) -> None:
    """One progress line on stderr."""
    out = file if file is not None else sys.stderr
    print(
        f"replay: {result.frames_sent} frames sent, log time {result.log_time_reached:.3f} s,"
        f" wall {result.wall_seconds:.1f} s ({speed_text})",
        file=out,
        flush=True,
    )
