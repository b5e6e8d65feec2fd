"""Decoded messages of an opened MCAP file: CAN frames of ``/can/...`` and JSON of any topic."""

from __future__ import annotations

import contextlib
import json
import logging
import os
from collections.abc import Iterator
from typing import IO, Any

import can
from mcap.records import Channel, Schema

from bus_sim.mcaplog import codec, reader
from bus_sim.mcaplog.codec import Skips, decode_batch, decode_frame
from bus_sim.mcaplog.reader import McapFile
from bus_sim.mcaplog.schema import CAN_FRAME_BATCH_SCHEMA_NAME, CAN_TOPIC_PREFIX, topic_channel

LOG = logging.getLogger(__name__)


def warn_if_truncated(mf: McapFile) -> None:
    if mf.truncated:
        LOG.warning("%s: MCAP file is truncated (%s)", mf.name, mf.problem)


class _DropTruncation(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "truncated" not in record.getMessage()


@contextlib.contextmanager
def quiet_truncation() -> Iterator[None]:
    """Hold back the MCAP modules' own "truncated" log lines while a command that prints its
    own one reads a log (the other warnings of the reader pass)."""
    loggers = (codec.LOG, reader.LOG, LOG)
    flt = _DropTruncation()
    for logger in loggers:
        logger.addFilter(flt)
    try:
        yield
    finally:
        for logger in loggers:
            logger.removeFilter(flt)


def iter_frames(
    mf: McapFile,
    channels: set[str] | None = None,
    json_sink: dict[str, list] | None = None,
    skips: Skips | None = None,
) -> Iterator[can.Message]:
    """The CAN frames of every ``/can/<channel>`` topic (or of ``channels`` only), in log-time
    order, both schemas (``bess_hil.CanFrame`` and ``bess_hil.CanFrameBatch``).

    ``json_sink``: topic -> list; the JSON messages of those topics are decoded and appended
    to their list as they pass (in the same read of the file), not yielded (a message that is
    not a JSON object is skipped).

    What is skipped is counted in ``skips`` (one is made when not given) and said on the
    ``bus_sim.mcap_can`` logger, the first of each kind at once and the count at the end:
    frames no CAN bus could carry (:func:`~bus_sim.mcaplog.codec.decode_frame`), damaged
    messages, and the messages of a ``/can/`` topic in another message encoding than JSON
    (bess-hil reads only its own JSON schemas).
    """
    sink = json_sink or {}
    if skips is None:
        skips = Skips(mf.name)

    def want(channel: Channel, schema: Schema | None) -> bool:
        if channel.topic in sink:
            return channel.message_encoding == "json"
        if not channel.topic.startswith(CAN_TOPIC_PREFIX):
            return False
        return channels is None or channel.topic[len(CAN_TOPIC_PREFIX) :] in channels

    try:
        for channel, schema, message in mf.messages(want):
            records = sink.get(channel.topic)
            if records is not None:
                try:
                    record = json.loads(message.data)
                except (ValueError, RecursionError) as exc:
                    skips.add(channel.topic, "message", "not JSON", " ".join(str(exc).split())[:80])
                    continue
                if not isinstance(record, dict):
                    skips.add(channel.topic, "message", "not a JSON object")
                    continue
                records.append(record)
                continue
            if channel.message_encoding != "json":
                skips.add(
                    channel.topic, "message",
                    f"message encoding {channel.message_encoding!r}, not json (bess-hil reads"
                    " its JSON schemas only)",
                )  # fmt: skip
                continue
            default = topic_channel(channel.topic)
            if schema is not None and schema.name == CAN_FRAME_BATCH_SCHEMA_NAME:
                yield from decode_batch(
                    message.data, message.log_time, default, channel.topic, skips
                )
            else:
                frame = decode_frame(message.data, message.log_time, default, channel.topic, skips)
                if frame is not None:
                    yield frame
    finally:
        skips.report()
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
                except (ValueError, RecursionError):
                    LOG.warning("%s: skipping a message that is not JSON", channel.topic)
                    continue
                yield channel.topic, message.log_time, obj
        finally:
            warn_if_truncated(mf)
            mf.close()

    return generate()
