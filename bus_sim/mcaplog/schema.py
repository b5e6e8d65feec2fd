"""The JSON schemas of bess-hil's CAN topics and their topic names (see the package docstring).

``bess_hil.CanFrame``: one frame per MCAP message; ``bess_hil.CanFrameBatch``: the compact form,
up to ``frames_per_message`` consecutive frames of one channel per message, as columns.
"""

from __future__ import annotations

from typing import Any

#: Name of the JSON schema of the ``/can/<channel>`` topics.
CAN_FRAME_SCHEMA_NAME = "bess_hil.CanFrame"

#: The JSON schema of one CAN frame.
CAN_FRAME_SCHEMA: dict[str, Any] = {
    "title": CAN_FRAME_SCHEMA_NAME,
    "description": "One CAN or CAN FD frame as python-can's can.Message holds it.",
    "type": "object",
    "properties": {
        "timestamp": {"type": "number", "description": "time of the frame, s"},
        "arbitration_id": {"type": "integer", "minimum": 0, "maximum": 0x1FFFFFFF},
        "is_extended_id": {"type": "boolean"},
        "is_remote_frame": {"type": "boolean"},
        "is_error_frame": {"type": "boolean"},
        "is_fd": {"type": "boolean"},
        "bitrate_switch": {"type": "boolean"},
        "error_state_indicator": {"type": "boolean"},
        "is_rx": {"type": "boolean"},
        "dlc": {"type": "integer", "minimum": 0, "maximum": 64},
        "data": {"type": "string", "contentEncoding": "base64"},
        "channel": {"type": ["string", "integer", "null"]},
    },
    "required": [
        "timestamp",
        "arbitration_id",
        "is_extended_id",
        "is_remote_frame",
        "is_error_frame",
        "is_fd",
        "bitrate_switch",
        "error_state_indicator",
        "is_rx",
        "dlc",
        "data",
        "channel",
    ],
}

#: Name of the JSON schema of the compact form of ``/can/<channel>`` (several frames per MCAP
#: message), written when a writer is given ``frames_per_message`` > 1.
CAN_FRAME_BATCH_SCHEMA_NAME = "bess_hil.CanFrameBatch"

#: Flag bits of :data:`CAN_FRAME_BATCH_SCHEMA`'s ``flags`` (the booleans of ``bess_hil.CanFrame``).
FLAG_BITS: dict[str, int] = {
    "is_extended_id": 1,
    "is_remote_frame": 2,
    "is_error_frame": 4,
    "is_fd": 8,
    "bitrate_switch": 16,
    "error_state_indicator": 32,
    "is_rx": 64,
}

_INT_ARRAY = {"type": "array", "items": {"type": "integer"}}

#: The JSON schema of a batch of frames: the fields of ``bess_hil.CanFrame`` as columns.
CAN_FRAME_BATCH_SCHEMA: dict[str, Any] = {
    "title": CAN_FRAME_BATCH_SCHEMA_NAME,
    "description": "Consecutive CAN or CAN FD frames of one channel, field by field as columns"
    " (frame i is element i of every array). Holds exactly what bess_hil.CanFrame holds.",
    "type": "object",
    "properties": {
        "channel": {"type": ["string", "integer", "null"]},
        "dt_ns": {
            **_INT_ARRAY,
            "description": "frame time minus the previous frame's (the first: minus the MCAP"
            " log_time), ns; frame time, s = (log_time + sum of dt_ns up to i) / 1e9, correctly"
            " rounded to a double",
        },
        "timestamp": {
            "type": "array",
            "items": {"type": "number"},
            "description": "the exact frame timestamps, s; present only when some timestamp is"
            " not the correctly rounded ns time / 1e9 (then it is authoritative)",
        },
        "arbitration_id": _INT_ARRAY,
        "flags": {
            **_INT_ARRAY,
            "description": "bit mask: 1 is_extended_id, 2 is_remote_frame, 4 is_error_frame,"
            " 8 is_fd, 16 bitrate_switch, 32 error_state_indicator, 64 is_rx",
        },
        "dlc": _INT_ARRAY,
        "size": {
            **_INT_ARRAY,
            "description": "payload bytes per frame; present only when some frame's payload"
            " length differs from its dlc (absent: size = dlc)",
        },
        "data": {
            "type": "string",
            "contentEncoding": "base64",
            "description": "the payloads of all frames, concatenated, base64",
        },
    },
    "required": ["channel", "dt_ns", "arbitration_id", "flags", "dlc", "data"],
}

#: Topic prefix of raw CAN frames.
CAN_TOPIC_PREFIX = "/can/"

#: Channel name used in the topic of frames without a channel.
DEFAULT_CHANNEL = "can0"


def frame_topic(channel: Any) -> str:
    """The MCAP topic of frames of ``channel`` (``/can/can0`` when it is ``None``)."""
    return CAN_TOPIC_PREFIX + (
        DEFAULT_CHANNEL if channel is None or channel == "" else str(channel)
    )


def topic_channel(topic: str) -> str | None:
    """The bus channel name of a ``/can/<channel>`` topic (``None`` for another topic)."""
    if not topic.startswith(CAN_TOPIC_PREFIX):
        return None
    return topic[len(CAN_TOPIC_PREFIX) :] or None
