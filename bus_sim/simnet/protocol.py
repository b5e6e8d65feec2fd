"""The messages between a simulated bus's host and its remote controllers: the host's ROUTER
socket; two DEALER sockets per client, one that receives (it says hello: its identity ends in
``r``) and one that sends everything else (the same identity ending in ``t``), so a client's
receiving thread waits on its socket while other threads send.

Every message is one ZeroMQ frame whose first byte is its kind. Frames travel in the zmq
interface's format (:mod:`bus_sim.zmqbus.framing`: every python-can field survives the trip);
the rest is JSON.

Client to host:

``H`` + JSON
    hello: ``name``, ``rank``, ``filters``, ``receive_own_messages``,
    ``receive_error_frames``, ``tx_fifo``, ``answers``; the host attaches a controller
    (a :class:`bus_sim.simbus.Port`) and answers ``W``.
``C`` + JSON
    configure: any of ``name``, ``rank``, ``filters``, ``answers``, ``receive_own_messages``.
``S`` + frame
    send: offer the frame to the wire from this controller.
``A`` + 8 bytes
    acknowledge: every frame delivered up to this sequence number has been handled and its
    answers sent (they came before the ``A``).
``X``
    flush: drop this controller's frames not on the wire yet.
``B``
    bye: detach the controller (its pending frames are dropped).

Host to client:

``W`` + JSON
    welcome: ``channel``, ``bitrate``, ``data_bitrate``, ``clock``.
``R`` + 8 bytes sequence + 1 byte flags + frame
    a frame delivered to this controller when its last bit left the wire, its timestamp the
    end of its EOF; :data:`ANSWER` set: the host waits (lockstep) for the ``A`` of this
    sequence number before the wire goes on; :data:`OWN` set: the controller's own frame
    back (``is_rx`` False).
``E`` + text
    the host refused the client (one line); the client raises it.
"""

from __future__ import annotations

import json
import struct
from typing import Any

import can

from bus_sim.zmqbus import framing

HELLO = b"H"
CONFIGURE = b"C"
SEND = b"S"
ACK = b"A"
FLUSH = b"X"
BYE = b"B"
WELCOME = b"W"
FRAME = b"R"
REFUSED = b"E"

#: Flag of a delivered frame the host waits on (lockstep) until the client acknowledges it.
ANSWER = 0x01
#: Flag of a controller's own frame coming back (``receive_own_messages``).
OWN = 0x02

_SEQ = struct.Struct(">Q")
_DELIVERY = struct.Struct(">QB")
_NO_SENDER = bytes(8)


def tx_identity(rx_identity: bytes) -> bytes:
    """The identity of a client's sending socket, given its receiving socket's."""
    return rx_identity[:-1] + b"t"


def control(kind: bytes, payload: dict[str, Any]) -> bytes:
    return kind + json.dumps(payload, separators=(",", ":")).encode("utf-8")


def parse_control(body: bytes) -> dict[str, Any]:
    """The JSON of a control message; ``ValueError`` for anything but a JSON object."""
    value = json.loads(body[1:].decode("utf-8"))
    if not isinstance(value, dict):
        raise ValueError("not a JSON object")
    return value


def _channel(msg: can.Message) -> bytes:
    return b"" if msg.channel is None else str(msg.channel).encode("utf-8")[:255]


def send(msg: can.Message) -> bytes:
    return SEND + framing.encode(msg, _NO_SENDER, 0, msg.timestamp, _channel(msg))


def frame(msg: can.Message, seq: int, flags: int) -> bytes:
    body = framing.encode(msg, _NO_SENDER, 0, msg.timestamp, _channel(msg))
    return FRAME + _DELIVERY.pack(seq, flags) + body


def parse_send(body: bytes) -> can.Message:
    """The frame of an ``S`` message (``struct.error`` / ``ValueError`` when malformed)."""
    return framing.decode(body[1:])[0]


def parse_frame(body: bytes) -> tuple[can.Message, int, int]:
    """The frame, sequence number and flags of an ``R`` message."""
    seq, flags = _DELIVERY.unpack_from(body, 1)
    msg = framing.decode(body[1 + _DELIVERY.size :], is_rx=not flags & OWN)[0]
    return msg, seq, flags


def ack(seq: int) -> bytes:
    return ACK + _SEQ.pack(seq)


def parse_ack(body: bytes) -> int:
    return _SEQ.unpack_from(body, 1)[0]


def filters_json(filters) -> list[dict[str, Any]] | None:
    if not filters:
        return None
    return [
        {"can_id": int(f["can_id"]), "can_mask": int(f["can_mask"]),
         "extended": bool(f.get("extended", False))}
        for f in filters
    ]  # fmt: skip


def is_remote(channel: object) -> bool:
    """A channel that names a host's endpoint (``ipc://PATH``, ``tcp://HOST:PORT``), not a
    medium of this process."""
    return isinstance(channel, str) and channel.strip().startswith(("ipc://", "tcp://"))


def check_endpoint(channel: str) -> str:
    """``channel`` as a ZeroMQ endpoint (``ValueError`` naming what is wrong)."""
    channel = channel.strip()
    scheme, _, rest = channel.partition("://")
    if scheme == "ipc":
        if not rest:
            raise ValueError(f"channel {channel!r}: ipc:// needs a path")
        if len(rest) > 107:
            raise ValueError(f"channel {channel!r}: ipc path longer than 107 characters")
        return channel
    if scheme == "tcp":
        host, sep, port = rest.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"channel {channel!r}: tcp://HOST:PORT with a port of 1..65535")
        return channel
    raise ValueError(f"channel {channel!r}: give ipc://PATH or tcp://HOST:PORT")
