"""The wire format of a frame on the ZeroMQ bus: one ZeroMQ message per CAN frame.

Layout (big-endian), :data:`HEADER` then the channel name then the data bytes::

    offset size field
    0      4    topic: arbitration id, bit 31 set for an extended (29-bit) id
    4      8    sender: random id of the sending bus (own-frame suppression, sequences)
    12     4    seq: per sender and topic, +1 per frame, mod 2**32 (receivers count gaps)
    16     8    timestamp: float64, s (the sender's message timestamp; time.time() at send
                when the message has none, i.e. 0.0)
    24     1    flags: FLAG_* bits (remote, error, FD, BRS, ESI)
    25     1    dlc: python-can's ``Message.dlc`` (a byte count; a remote frame's too)
    26     1    n: length of the channel name (UTF-8), 0 for none
    27     n    channel name
    27+n   ...  data (0..64 bytes)

The topic comes first and has a fixed width, so a ZeroMQ prefix subscription on the 4 topic
bytes selects exactly one identifier (:func:`topic`). A probe (:data:`PROBE_TOPIC` followed by
the sender id) carries no frame: a bus sends it to itself to learn that its subscriptions
have reached the proxy (:meth:`bus_sim.zmqbus.bus.ZmqBus.wait_ready`).
"""

from __future__ import annotations

import struct

import can

HEADER = struct.Struct(">I8sIdBBB")
#: Bytes of the topic + sender prefix (the key of a sequence).
KEY_LEN = 12
EXTENDED = 0x8000_0000
#: Topic of a probe frame: no CAN identifier encodes to it (bit 31 + 31 set bits).
PROBE_TOPIC = b"\xff\xff\xff\xff"

FLAG_REMOTE = 0x01
FLAG_ERROR = 0x02
FLAG_FD = 0x04
FLAG_BRS = 0x08
FLAG_ESI = 0x10

_TOPIC = struct.Struct(">I")


def topic_int(arbitration_id: int, extended: bool) -> int:
    """The topic of an identifier as an integer (bit 31: extended)."""
    return (arbitration_id | EXTENDED) if extended else arbitration_id


def topic(arbitration_id: int, extended: bool) -> bytes:
    """The 4 topic bytes of an identifier: the exact prefix subscription for it."""
    return _TOPIC.pack(topic_int(arbitration_id, extended))


def flags_of(msg: can.Message) -> int:
    return (
        (FLAG_REMOTE if msg.is_remote_frame else 0)
        | (FLAG_ERROR if msg.is_error_frame else 0)
        | (FLAG_FD if msg.is_fd else 0)
        | (FLAG_BRS if msg.bitrate_switch else 0)
        | (FLAG_ESI if msg.error_state_indicator else 0)
    )


def encode(msg: can.Message, sender: bytes, seq: int, timestamp: float, channel: bytes) -> bytes:
    """One frame as a ZeroMQ message body (``channel``: UTF-8 name, at most 255 bytes)."""
    head = HEADER.pack(
        topic_int(msg.arbitration_id, msg.is_extended_id),
        sender,
        seq,
        timestamp,
        flags_of(msg),
        msg.dlc,
        len(channel),
    )
    return head + channel + bytes(msg.data)


def probe(sender: bytes) -> bytes:
    """A probe frame of ``sender`` (topic :data:`PROBE_TOPIC`)."""
    return HEADER.pack(0xFFFF_FFFF, sender, 0, 0.0, 0, 0, 0)


def decode(body: bytes, is_rx: bool = True) -> tuple[can.Message, int]:
    """The message and its sequence number; ``channel`` is None when the sender gave none.
    ``struct.error`` for a body shorter than the header, ``ValueError`` for a DLC or data
    python-can refuses."""
    t, _sender, seq, ts, flags, dlc, n = HEADER.unpack_from(body)
    start = HEADER.size
    channel = body[start : start + n].decode("utf-8", errors="replace") if n else None
    if not flags and len(body) - start - n <= 64:  # a plain data frame: the other fields' defaults
        return can.Message(
            timestamp=ts,
            arbitration_id=t & 0x1FFF_FFFF,
            is_extended_id=bool(t & EXTENDED),
            dlc=dlc,
            data=body[start + n :],
            channel=channel,
            is_rx=is_rx,
        ), seq
    msg = can.Message(
        timestamp=ts,
        arbitration_id=t & 0x1FFF_FFFF,
        is_extended_id=bool(t & EXTENDED),
        is_remote_frame=bool(flags & FLAG_REMOTE),
        is_error_frame=bool(flags & FLAG_ERROR),
        is_fd=bool(flags & FLAG_FD),
        bitrate_switch=bool(flags & FLAG_BRS),
        error_state_indicator=bool(flags & FLAG_ESI),
        dlc=dlc,
        data=body[start + n :],
        channel=channel,
        is_rx=is_rx,
        check=len(body) - start - n > 64,
    )
    return msg, seq
