"""Decoded messages of an opened MCAP file: CAN frames of ``/can/...`` and JSON of any topic."""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterator
from typing import IO, Any

import can
from mcap.records import Channel, Schema

from bus_sim.mcaplog.codec import decode_batch, decode_frame
from bus_sim.mcaplog.reader import McapFile
from bus_sim.mcaplog.schema import CAN_FRAME_BATCH_SCHEMA_NAME, CAN_TOPIC_PREFIX, topic_channel

LOG = logging.getLogger("bus_sim.mcap_can")


def warn_if_truncated(mf: McapFile) -> None:
    if mf.truncated:
        LOG.warning("%s: MCAP file is truncated (%s)", mf.name, mf.problem)


def iter_frames(
    mf: McapFile,
    channels: set[str] | None = None,
    json_sink: dict[str, list] | None = None,
) -> Iterator[can.Message]:
    """The CAN frames of every ``/can/<channel>`` topic (or of ``channels`` only), in log-time
    order, both schemas (``bess_hil.CanFrame`` and ``bess_hil.CanFrameBatch``).

    ``json_sink``: topic -> list; the JSON messages of those topics are decoded and appended
    to their list as they pass (in the same read of the file), not yielded.
    """
    sink = json_sink or {}

    def want(channel: Channel, schema: Schema | None) -> bool:
        if channel.message_encoding != "json":
            return False
        if channel.topic in sink:
            return True
        if not channel.topic.startswith(CAN_TOPIC_PREFIX):
            return False
        return channels is None or channel.topic[len(CAN_TOPIC_PREFIX) :] in channels

    try:
        for channel, schema, message in mf.messages(want):
            records = sink.get(channel.topic)
            if records is not None:
                try:
                    records.append(json.loads(message.data))
                except ValueError:
                    LOG.warning("%s: skipping a message that is not JSON", channel.topic)
                continue
            default = topic_channel(channel.topic)
            if schema is not None and schema.name == CAN_FRAME_BATCH_SCHEMA_NAME:
                yield from decode_batch(message.data, message.log_time, default, channel.topic)
            else:
                frame = decode_frame(message.data, message.log_time, default, channel.topic)
                if frame is not None:
                    yield frame
    finally:
        warn_if_truncated(mf)


def iter_json(
    path: str | os.PathLike[str] | IO[bytes],
    topics: str | list[str] | set[str] | tuple[str, ...] | None = None,
) -> Iterator[tuple[str, int, Any]]:
    """Yield ``(topic, log_time_ns, decoded JSON)`` for the JSON messages of an MCAP file.

    ``topics``: a topic or collection of topics to keep (all JSON topics when ``None``). Messages
    come in log-time order; a truncated file ends at its last finished chunk (with a warning).
    """
    wanted = {topics} if isinstance(topics, str) else (None if topics is None else set(topics))
    mf = McapFile(path)

    def want(channel: Channel, schema: Schema | None) -> bool:
        return channel.message_encoding == "json" and (wanted is None or channel.topic in wanted)

    def generate() -> Iterator[tuple[str, int, Any]]:
        try:
            for channel, _, message in mf.messages(want):
                try:
                    obj = json.loads(message.data)
                except ValueError:
                    LOG.warning("%s: skipping a message that is not JSON", channel.topic)
                    continue
                yield channel.topic, message.log_time, obj
        finally:
            warn_if_truncated(mf)
            mf.close()

    return generate()
