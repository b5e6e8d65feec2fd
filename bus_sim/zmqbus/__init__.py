"""CAN over ZeroMQ: a python-can interface whose buses meet at a ZeroMQ XPUB/XSUB proxy.

Open it like any python-can bus (the ``can.interface`` entry point ``zmq``), with a proxy
running (:class:`Broker` in a process of the run, or ``bess-hil broker CHANNEL``)::

    with Broker("tcp://127.0.0.1:5555"):
        bus = can.Bus(interface="zmq", channel="tcp://127.0.0.1:5555",
                      can_filters=[{"can_id": 0x080, "can_mask": 0x7FF, "extended": False}])

One module per job:

- :mod:`.framing`: one ZeroMQ message per frame; the fixed-width topic (the arbitration id)
  first, then sender, sequence number, timestamp, flags, DLC, channel, data: every python-can
  field survives the trip.
- :mod:`.endpoints`: how one channel string names the proxy's two endpoints (``ipc://PATH``
  on one host, ``tcp://HOST:PORT`` across hosts: PORT for publishing, PORT+1 for subscribing).
- :mod:`.subscriptions`: acceptance filters as prefix subscriptions (filtering before a
  frame reaches Python; masks too wide fall back to everything plus python-can's filter).
- :mod:`.sequence`: lost frames counted from the per-sender, per-identifier sequence numbers.
- :mod:`.bus`: :class:`ZmqBus` (own frames dropped unless ``receive_own_messages``; a probe
  through the proxy at open so no early frame is lost to ZeroMQ's asynchronous subscribing;
  counters ``frames_sent``, ``frames_received``, ``frames_lost``).
- :mod:`.broker`: :class:`Broker`, ZeroMQ's proxy in native code in a thread.
"""

from __future__ import annotations

from .broker import Broker, BrokerError
from .bus import DEFAULT_HWM, ZmqBus
from .endpoints import ChannelError, Endpoints, endpoints, private_channel
from .subscriptions import topics

__all__ = [
    "DEFAULT_HWM",
    "Broker",
    "BrokerError",
    "ChannelError",
    "Endpoints",
    "ZmqBus",
    "endpoints",
    "private_channel",
    "topics",
]
