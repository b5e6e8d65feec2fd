"""``bess-hil replay --live``: a log served to Foxglove as its frames are played onto the bus.

:class:`ReplayFeed` reads the log once per loop and paces it itself (its recorded timing
divided by the speed; the player then sends each frame as it comes): every message of a
bess-hil MCAP log, of every topic (``/can``, ``/signals``, ``/sim/truth``, ...), goes to the
live view at its due time with the bytes stored in the file, under the file's channels and
schema names, and the frames of its ``/can`` topics go on to the player. A log of another
format (BLF, ASC, candump, ...) is served as a run log would hold it: its frames on
``/can/<channel>`` (``bess_hil.CanFrame``) and their signals decoded with the DBC on
``/signals/<Kind>/<node>`` (``tick``: the last Sync's), in the same JSON as a run log's.

``--start``/``--stop`` count from the log's first frame, as without ``--live``; the playback
range the server announces is that part of the log. Foxglove's play and pause hold the
replay (and a new speed from its playback bar is taken up); seek is not offered.
"""

from __future__ import annotations

import heapq
import json
import os
import threading
import time
from collections.abc import Iterator
from typing import Any

import can

from bus_sim.live.server import LiveServer
from bus_sim.mcaplog.codec import Skips, channel_json, decode_batch, decode_frame, encode_frame
from bus_sim.mcaplog.reader import McapFile
from bus_sim.mcaplog.schema import (
    CAN_FRAME_BATCH_SCHEMA_NAME,
    CAN_FRAME_SCHEMA,
    CAN_FRAME_SCHEMA_NAME,
    CAN_TOPIC_PREFIX,
    frame_topic,
    topic_channel,
)
from bus_sim.tools import replay as rp

_NS = 1_000_000_000


def _schema_text(schema: dict[str, Any]) -> bytes:
    """A JSON schema's text as the MCAP writer stores it (compact, sorted keys)."""
    return json.dumps(schema, separators=(",", ":"), sort_keys=True).encode()


class ReplayFeed:
    """One log served while it is replayed (see the module docstring).

    ``speed``: the recorded speed times this; ``None``: as fast as possible.
    """

    def __init__(
        self,
        path: str,
        *,
        speed: float | None,
        start: float | None = None,
        stop: float | None = None,
        clock=time.monotonic,
    ) -> None:
        self.path = os.fspath(path)
        self.is_mcap = self.path.lower().endswith(".mcap")
        self.speed = speed
        self.start = start
        self.stop = stop
        self.truncated = False
        self.problem: str | None = None
        self.server: LiveServer | None = None
        self._clock = clock
        self._cond = threading.Condition()
        self._paused = False
        self._paused_at = 0.0
        self._wall0: float | None = None  # pacing: wall time of log time _t0
        self._t0 = 0
        self._now_ns = 0
        self._advertised: set[int] = set()

    # -- what the server announces -------------------------------------------------------------

    def playback_range(self) -> tuple[int, int] | None:
        """``(first, last)`` log time (ns) the replay plays; None when the log does not say
        (a log of another format, a cut MCAP file)."""
        if not self.is_mcap:
            return None
        mf = McapFile(self.path)
        try:
            summary = mf.summary
            if summary is None or summary.statistics is None:
                return None
            first = next((m.log_time for _, _, m in mf.messages(lambda c, s: _is_frames(c))), None)
            end = summary.statistics.message_end_time
        finally:
            mf.close()
        if first is None:
            return None
        lo = first + round((self.start or 0.0) * _NS)
        hi = end if self.stop is None else min(end, first + round(self.stop * _NS))
        return lo, max(lo, hi)

    def attach(self, server: LiveServer) -> None:
        self.server = server
        server.on_playback = self._on_playback

    # -- one pass over the log -----------------------------------------------------------------

    def frames(self) -> Iterator[can.Message]:
        """Every frame of the log, each when it is due (those outside ``--start``/``--stop`` at
        once: the player skips them, as without ``--live``); the messages served on the way."""
        self._wall0 = None
        self._advertised.clear()  # (a new pass advertises again: channels are kept)
        self._state("Playing")
        if self.is_mcap:
            yield from self._mcap_pass()
        else:
            yield from self._frame_log_pass()
        self._state("Ended")

    def _mcap_pass(self) -> Iterator[can.Message]:
        mf = McapFile(self.path)
        skips = Skips(mf.name)
        server = self.server
        try:
            summary = mf.summary
            if summary is not None and server is not None:
                for channel in summary.channels.values():
                    self._advertise(channel, summary.schemas.get(channel.schema_id))
            t0: int | None = None
            pending: list[tuple[int, int, can.Message]] = []  # frames of batches, by time
            seq = 0
            for channel, schema, message in mf.messages(lambda c, s: True):
                t = message.log_time
                while pending and pending[0][0] <= t:
                    yield self._due(heapq.heappop(pending), t0)
                frames = _is_frames(channel)
                if t0 is None and frames:
                    t0 = t
                inside = self._in_range(t, t0)
                if inside:
                    self._pace(t)
                    self._serve(channel, schema, t, message.data)
                if not frames:
                    continue
                default = topic_channel(channel.topic)
                if schema is not None and schema.name == CAN_FRAME_BATCH_SCHEMA_NAME:
                    # a batch's frames go out each at its own time, merged with what follows
                    batch = decode_batch(message.data, t, default, channel.topic, skips)
                    if not inside and any(self._in_range(_ns(f.timestamp), t0) for f in batch):
                        self._serve(channel, schema, t, message.data)  # begins before --start
                    for one in batch:
                        heapq.heappush(pending, (_ns(one.timestamp), seq, one))
                        seq += 1
                    while pending and pending[0][0] <= t:
                        yield self._due(heapq.heappop(pending), t0)
                else:
                    frame = decode_frame(message.data, t, default, channel.topic, skips)
                    if frame is not None:
                        yield frame
            while pending:
                yield self._due(heapq.heappop(pending), t0)
        finally:
            skips.report()
            if mf.truncated:
                self.truncated, self.problem = True, mf.problem
            mf.close()

    def _frame_log_pass(self) -> Iterator[can.Message]:
        from bus_sim.logs.runlog import signal_schema, signal_topic
        from bus_sim.logs.signals_json import signals_json
        from dbc.codec import get_codec
        from dbc.errors import DecodeError

        codec = get_codec()
        server = self.server
        status = rp.ReplayResult()
        channels: dict[str, int] = {}
        tick = 0
        t0: int | None = None

        def channel_id(topic: str, name: str, schema: dict[str, Any]) -> int:
            known = channels.get(topic)
            if known is None:
                known = channels[topic] = len(channels) + 1
                if server is not None:
                    server.channel(known, topic, "json", name, "jsonschema",
                                   _schema_text(schema), {})  # fmt: skip
            return known

        try:
            for msg in rp.iter_log(self.path, status):
                payload, t = encode_frame(msg, channel_json(msg.channel))
                if t0 is None:
                    t0 = t
                if not self._in_range(t, t0):
                    yield msg  # (the player skips it: outside --start / --stop)
                    continue
                self._pace(t)
                if server is not None:
                    topic = frame_topic(msg.channel)
                    server.message(channel_id(topic, CAN_FRAME_SCHEMA_NAME, CAN_FRAME_SCHEMA),
                                   t, payload)  # fmt: skip
                    try:
                        d = codec.decode(msg)
                    except DecodeError:
                        d = None
                    if d is not None:
                        if d.kind == "Sync":
                            tick = int(d.signals.get("Tick") or 0)
                        cid = channel_id(
                            signal_topic(d.kind, d.node_id),
                            f"bess_hil.signals.{d.kind}",
                            signal_schema(d.kind),
                        )
                        server.message(cid, t, signals_json(tick, d.counter, d.signals))
                yield msg
        finally:
            if status.truncated:
                self.truncated, self.problem = True, status.problem

    # -- helpers --------------------------------------------------------------------------------

    def _due(self, entry: tuple[int, int, can.Message], t0: int | None) -> can.Message:
        """A frame of a batch, when it is due (outside --start / --stop: at once)."""
        if self._in_range(entry[0], t0):
            self._pace(entry[0])
        return entry[2]

    def _serve(self, channel: Any, schema: Any, t: int, data: bytes) -> None:
        if self.server is not None:
            self._advertise(channel, schema)
            self.server.message(channel.id, t, data)

    def _in_range(self, t: int, t0: int | None) -> bool:
        if t0 is None:  # before the first frame
            return self.start is None
        rel = t - t0
        if self.start is not None and rel < self.start * _NS:
            return False
        return self.stop is None or rel <= self.stop * _NS

    def _advertise(self, channel: Any, schema: Any) -> None:
        if channel.id in self._advertised or self.server is None:
            return
        self._advertised.add(channel.id)
        self.server.channel(
            channel.id,
            channel.topic,
            channel.message_encoding,
            schema.name if schema is not None else "",
            schema.encoding if schema is not None else "",
            bytes(schema.data) if schema is not None else b"",
            dict(channel.metadata),
        )

    def _pace(self, t: int) -> None:
        """Wait until log time ``t`` is due (and while paused); broadcast the time."""
        with self._cond:
            while self._paused:
                self._cond.wait(0.1)
            if self.speed is not None:
                if self._wall0 is None:
                    self._wall0, self._t0 = self._clock(), t
                while True:
                    delay = self._wall0 + (t - self._t0) / _NS / self.speed - self._clock()
                    if delay <= 0 and not self._paused:
                        break
                    self._cond.wait(delay if delay > 0 else 0.1)  # woken by play / pause
            self._now_ns = t
        if self.server is not None:
            self.server.time(t)

    def _state(self, status: str, request_id: str | None = None) -> Any:
        if self.server is None or not self.is_mcap:  # (no playback range: no playback state)
            return None
        state = self.server.playback_state(status, self._now_ns, self.speed or 1.0, request_id)
        if request_id is None:
            self.server.broadcast_playback(state)
        return state

    def _on_playback(self, request: Any) -> Any:
        """A play or pause from a client (the SDK's thread): hold or go on; a new speed."""
        from foxglove.websocket import PlaybackCommand

        with self._cond:
            now = self._clock()
            pause = request.playback_command == PlaybackCommand.Pause
            if pause and not self._paused:
                self._paused, self._paused_at = True, now
            elif not pause and self._paused:
                self._paused = False
                if self._wall0 is not None:
                    self._wall0 += now - self._paused_at
            speed = float(request.playback_speed or 0.0)
            if self.speed is not None and speed > 0 and speed != self.speed:
                if self._wall0 is not None:  # go on from here at the new speed
                    self._wall0, self._t0 = now, self._now_ns
                self.speed = speed
            self._cond.notify_all()
        return self._state("Paused" if self._paused else "Playing", request.request_id)


def _ns(timestamp: float) -> int:
    return round(timestamp * _NS)


def _is_frames(channel: Any) -> bool:
    return channel.topic.startswith(CAN_TOPIC_PREFIX) and channel.message_encoding == "json"
