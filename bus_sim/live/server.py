"""The Foxglove WebSocket server of one run (or one replay), on the ``foxglove-sdk`` package.

:class:`LiveServer` is a :class:`bus_sim.mcaplog.tap.Tap`: the run log hands it each channel
as it is registered (topic, message encoding, schema name, encoding and text, exactly as in
the file) and each message right after it was written, with the bytes written. The server
advertises the log's channels under the log's topics and schema names and sends a message on
to the clients subscribed to its channel; a channel nobody subscribed to costs one set lookup
per message (nothing is encoded, copied or queued). Each server has its own SDK
:class:`foxglove.Context`, so two runs in one process never share channels.

``wait_s`` (``--live-wait``): the first channel of the log (advertised before any message
is written) waits up to that long for a client to subscribe to it, so that a short run is
seen from its start.

Time: :meth:`time` broadcasts the run's simulated time (ns; the log time of its messages),
at most every :data:`TIME_EVERY_S` of wall time. A replay (``playback_range``) also offers
Foxglove's playback control: play and pause go to ``on_playback`` (seek is not offered:
frames already sent onto a bus cannot be taken back).

What the clients get: the channels the log has when they connect, then the messages from
their subscription on; a client that connects late does not get what was sent before (that
is in the log, for Foxglove to open afterwards). A client that reads slower than the run
writes loses the oldest messages of its queue (the SDK's per-client backlog,
:data:`BACKLOG`), never the run's.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from typing import Any, cast

from bus_sim.live.address import LiveAddress
from bus_sim.optional import require
from dbc.errors import BessHilError

#: Least wall time between two time broadcasts, s (a lockstep run flat out has thousands of
#: ticks a second; a client needs no more than its frame rate).
TIME_EVERY_S = 0.01
#: Messages queued per client before the oldest is dropped (the SDK's default is 1024).
BACKLOG = 4096
#: At the end, how long the clients' queues are given to drain before the server stops, s
#: (the SDK has no flush; stopping drops what is still queued).
DRAIN_S = 0.3


class LiveServerError(BessHilError):
    """The live view cannot start (port taken, host unknown, TLS files unreadable)."""


class LiveServer:
    """A Foxglove WebSocket server fed by a run log (see the module docstring)."""

    def __init__(
        self,
        address: LiveAddress,
        *,
        name: str,
        playback_range: tuple[int, int] | None = None,
        on_playback: Callable[[Any], Any] | None = None,
        tls: tuple[bytes, bytes] | None = None,
        wait_s: float | None = None,
    ) -> None:
        require("foxglove", "foxglove-sdk", "--live (the Foxglove WebSocket server)")
        import foxglove
        from foxglove.websocket import Capability

        self.address = address
        self._fox = foxglove
        self._lock = threading.Lock()
        self._channels: dict[int, Any] = {}  # log channel id -> the SDK's channel
        self._log_id: dict[int, int] = {}  # the SDK's channel id -> log channel id
        self._subscriptions: dict[int, int] = {}  # the SDK's channel id -> subscriptions
        self._listened: set[int] = set()  # log channel ids with a subscriber
        self._last_time = 0.0
        self.on_playback = on_playback
        self._wait_s = wait_s  # at the first channel: wait this long for a subscription
        self._subscribed_once = threading.Event()
        self.context = foxglove.Context()
        self.tls = tls is not None
        try:
            self.server = foxglove.start_server(
                name=f"bess-hil {name}",
                host=address.host,
                port=address.port,
                capabilities=[Capability.Time],
                # (the SDK's ServerListener is a protocol of every callback; ours has two)
                server_listener=cast(Any, _Listener(self)),
                supported_encodings=["json"],
                context=self.context,
                playback_time_range=playback_range,
                message_backlog_size=BACKLOG,
                tls_cert=tls[0] if tls else None,
                tls_key=tls[1] if tls else None,
            )
        except (RuntimeError, ValueError, OSError) as exc:
            reason = " ".join(str(exc).split()).removeprefix("FoxgloveError: ")
            raise LiveServerError(
                f"--live {address}: cannot start the live view: {reason}"
            ) from None
        self.port = int(self.server.port)
        self._stopped = False

    @property
    def url(self) -> str:
        return self.address.url(self.port, tls=self.tls)

    # -- the tap ------------------------------------------------------------------------------

    def channel(
        self,
        channel_id: int,
        topic: str,
        message_encoding: str,
        schema_name: str,
        schema_encoding: str,
        schema: bytes,
        metadata: Mapping[str, str],
    ) -> None:
        """Advertise a channel of the log (once per log channel id)."""
        if channel_id in self._channels or self._stopped:
            return
        fox = self._fox
        sdk_schema = None
        if schema_name:
            sdk_schema = fox.Schema(name=schema_name, encoding=schema_encoding, data=bytes(schema))
        channel = fox.Channel(
            topic,
            schema=sdk_schema,
            message_encoding=message_encoding,
            context=self.context,
            metadata=dict(metadata) or None,
        )
        base = channel.base
        with self._lock:
            self._channels[channel_id] = base
            sdk_id = base.id()
            self._log_id[sdk_id] = channel_id
            if self._subscriptions.get(sdk_id, 0) > 0:  # subscribed before we got here
                self._listened.add(channel_id)
        if self._wait_s is not None:  # (--live-wait: before the run's first message)
            wait, self._wait_s = self._wait_s, None
            self._subscribed_once.wait(wait)

    def message(self, channel_id: int, log_time_ns: int, payload: bytes) -> None:
        """Send a logged message to the clients subscribed to its channel (else nothing)."""
        if channel_id in self._listened:
            self._channels[channel_id].log(payload, log_time_ns)

    # -- time and playback ----------------------------------------------------------------------

    def time(self, time_ns: int, force: bool = False) -> None:
        """Broadcast the simulated time (at most every :data:`TIME_EVERY_S`, unless ``force``)."""
        now = time.monotonic()
        if self._stopped or (not force and now - self._last_time < TIME_EVERY_S):
            return
        self._last_time = now
        self.server.broadcast_time(max(int(time_ns), 0))

    def playback_state(self, status: str, time_ns: int, speed: float, request_id=None) -> Any:
        """The SDK's PlaybackState (``status``: Playing, Paused or Ended)."""
        from foxglove.websocket import PlaybackState, PlaybackStatus

        return PlaybackState(
            getattr(PlaybackStatus, status), max(int(time_ns), 0), float(speed), False, request_id
        )

    def broadcast_playback(self, state: Any) -> None:
        if not self._stopped:
            self.server.broadcast_playback_state(state)

    @property
    def listened(self) -> bool:
        """Some client is subscribed to some channel."""
        return bool(self._listened)

    def stop(self) -> None:
        """Close the channels and stop the server (the clients are disconnected), after
        :data:`DRAIN_S` when a client listens. Idempotent."""
        if self._stopped:
            return
        if self._listened:
            time.sleep(DRAIN_S)  # the last messages to the clients (see DRAIN_S)
        self._stopped = True
        with self._lock:
            self._listened.clear()
            channels = list(self._channels.values())
        for channel in channels:
            channel.close()
        self.server.stop()

    # -- the SDK's listener ---------------------------------------------------------------------

    def _subscribed(self, sdk_id: int, step: int) -> None:
        with self._lock:
            count = max(self._subscriptions.get(sdk_id, 0) + step, 0)
            self._subscriptions[sdk_id] = count
            if count:
                self._subscribed_once.set()
            log_id = self._log_id.get(sdk_id)
            if log_id is None:
                return
            if count:
                self._listened.add(log_id)
            else:
                self._listened.discard(log_id)


class _Listener:
    """The SDK's server listener: subscriptions and playback requests (called on its threads)."""

    def __init__(self, server: LiveServer) -> None:
        self._server = server

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self._server._subscribed(channel.id, 1)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        self._server._subscribed(channel.id, -1)

    def on_playback_control_request(self, request: Any) -> Any:
        handler = self._server.on_playback
        return None if handler is None else handler(request)
