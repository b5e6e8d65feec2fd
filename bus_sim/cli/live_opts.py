"""The command line's side of the live view: ``--live`` and its checks, one server per command.

``run`` and ``sim`` (:func:`live_view`): the server starts before the run, the run log is
tapped (bus_sim/mcaplog/tap.py) and the run's progress display wrapped in a
:class:`bus_sim.live.pacing.LivePacer`; ``replay`` (:func:`replay_view`): the server announces
the log's playback range and a :class:`bus_sim.live.replay_feed.ReplayFeed` feeds it. The URL
goes to stderr, as one line, before anything runs; the server stops when the command ends
(its clients are disconnected).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Iterator
from typing import Any

from bus_sim.cli.argtypes import TIMEOUT_S
from bus_sim.live.address import LiveAddress, parse_live_address
from dbc.errors import BessHilError

#: The layout shipped for the live view and for logs (README "Live view").
LAYOUT = "docs/foxglove/bess_hil_layout.json"


def add_live_arguments(parser: argparse.ArgumentParser, what: str = "the run") -> None:
    """``--live [HOST:]PORT`` and the TLS files of its server."""
    group = parser.add_argument_group("live view (Foxglove WebSocket, README 'Live view')")
    group.add_argument(
        "--live",
        type=parse_live_address,
        metavar="[HOST:]PORT",
        help=f"serve {what} to Foxglove on a WebSocket while it goes: the log's topics and "
        "schemas (host default 127.0.0.1; PORT 0: a free port; the URL goes to stderr)",
    )
    group.add_argument(
        "--live-tls-cert",
        metavar="PEM",
        help="--live over TLS (wss://): the server's certificate, PEM (with --live-tls-key)",
    )
    group.add_argument("--live-tls-key", metavar="PEM", help="its private key, PEM (PKCS#8)")
    group.add_argument(
        "--live-wait",
        type=TIMEOUT_S,
        metavar="S",
        help=f"before the first message of {what}, wait up to S s for a client to subscribe "
        "(a client that connects later sees only what comes after)",
    )


def check_wall_clock_options(args: argparse.Namespace) -> None:
    """Outside ``--realtime``: ``--time-scale`` paces a ``--live`` lockstep run, ``--cycle-ms``
    and a ``--time-scale`` without ``--live`` are one line."""
    if args.realtime:
        return
    live = getattr(args, "live", None) is not None
    for option, value in (("--time-scale", args.time_scale), ("--cycle-ms", args.cycle_ms)):
        if value is None or (option == "--time-scale" and live):
            continue
        also = " (or a --live lockstep run, which it paces)" if option == "--time-scale" else ""
        raise BessHilError(f"{option} {value:g}: only a --realtime run has a wall clock{also}")


def _wait(args: argparse.Namespace) -> float | None:
    wait = getattr(args, "live_wait", None)
    if wait is not None and getattr(args, "live", None) is None:
        raise BessHilError(f"--live-wait {wait:g}: only with --live")
    return wait


def _tls(args: argparse.Namespace) -> tuple[bytes, bytes] | None:
    cert, key = getattr(args, "live_tls_cert", None), getattr(args, "live_tls_key", None)
    if cert is None and key is None:
        return None
    if getattr(args, "live", None) is None:
        raise BessHilError("--live-tls-cert/--live-tls-key: only with --live")
    if cert is None or key is None:
        given = "--live-tls-cert" if cert is not None else "--live-tls-key"
        raise BessHilError(f"{given}: give --live-tls-cert and --live-tls-key together")
    out = []
    for option, path in (("--live-tls-cert", cert), ("--live-tls-key", key)):
        try:
            with open(path, "rb") as fh:
                out.append(fh.read())
        except OSError as exc:
            raise BessHilError(f"{option} {path}: cannot read: {exc.strerror or exc}") from None
    return out[0], out[1]


def _warn_if_open(address: LiveAddress, tls: bool) -> None:
    if not address.loopback:
        how = (
            "over TLS, without authentication" if tls else "unencrypted and without authentication"
        )
        print(
            f"bess-hil: warning: --live {address}: the live view is served {how} to whoever "
            "can reach that address (README 'Live view': --live-tls-cert, --live-tls-key)",
            file=sys.stderr,
        )


def _announce(server: Any, wait: float | None) -> None:
    waiting = f"; waiting up to {wait:g} s for a client" if wait is not None else ""
    print(
        f"bess-hil: live view on {server.url} (Foxglove: Open connection, Foxglove WebSocket; "
        f"layout {LAYOUT}){waiting}",
        file=sys.stderr,
        flush=True,
    )


class LiveSession:
    """What a run gets of its live view: :meth:`progress` wraps its progress display."""

    def __init__(self, server: Any = None, period_s: float = 0.0, time_scale: float | None = None):
        self.server = server
        self.period_s = period_s
        self.time_scale = time_scale

    def progress(self, inner: Any) -> Any:
        if self.server is None:
            return inner
        from bus_sim.live.pacing import LivePacer

        return LivePacer(inner, self.server, period_s=self.period_s, time_scale=self.time_scale)


@contextlib.contextmanager
def live_view(
    args: argparse.Namespace,
    scenario: Any,
    *,
    realtime: Any = None,
    sync_timeout_s: float | None = None,
    nodes_elsewhere: bool = False,
) -> Iterator[LiveSession]:
    """The live view of a ``run`` or ``sim`` (none without ``--live``).

    A paced lockstep run (``--time-scale``) with node processes must tick faster than the
    nodes' Sync-silence time (``sync_timeout_s``), or they stop: one line before the run;
    against nodes started elsewhere (``nodes_elsewhere``) their default (10 s) is a warning.
    """
    address: LiveAddress | None = getattr(args, "live", None)
    tls, wait = _tls(args), _wait(args)
    if address is None:
        yield LiveSession()
        return
    period_s = scenario.timing.period_s
    scale = None if realtime is not None else getattr(args, "time_scale", None)
    if scale is not None:
        from bus_sim.core.realtime import MAX_TICK_WALL_S

        tick_wall = period_s / scale
        if tick_wall > MAX_TICK_WALL_S:
            raise BessHilError(
                f"--time-scale {scale:g}: a tick would take {tick_wall:g} s of wall time; a paced "
                f"tick takes at most {MAX_TICK_WALL_S:g} s (--time-scale "
                f"{period_s / MAX_TICK_WALL_S:.6g} or more)"
            )
        if sync_timeout_s is not None and tick_wall >= sync_timeout_s:
            raise BessHilError(
                f"--time-scale {scale:g}: a tick every {tick_wall:g} s of wall time; the node "
                f"processes stop after {sync_timeout_s:g} s without Sync (--sync-timeout): "
                f"give --time-scale above {period_s / sync_timeout_s:.6g}, or a longer "
                "--sync-timeout"
            )
        if nodes_elsewhere:
            from bus_sim.cli.node_cmd import DEFAULT_SYNC_TIMEOUT_S

            if tick_wall >= DEFAULT_SYNC_TIMEOUT_S:
                print(
                    f"bess-hil: warning: --time-scale {scale:g}: a tick every {tick_wall:g} s "
                    f"of wall time; bess-hil node stops after {DEFAULT_SYNC_TIMEOUT_S:g} s "
                    "without Sync unless started with a longer --sync-timeout",
                    file=sys.stderr,
                )
    _warn_if_open(address, tls is not None)
    from bus_sim.live.server import LiveServer
    from bus_sim.mcaplog.tap import attached

    server = LiveServer(address, name=scenario.name, tls=tls, wait_s=wait)
    try:
        _announce(server, wait)
        with attached(server):
            yield LiveSession(server, period_s, scale)
    finally:
        server.stop()


@contextlib.contextmanager
def replay_view(args: argparse.Namespace, speed: float | None) -> Iterator[Any]:
    """The live view of a ``replay``: a :class:`ReplayFeed` (None without ``--live``)."""
    address: LiveAddress | None = getattr(args, "live", None)
    tls, wait = _tls(args), _wait(args)
    if address is None:
        yield None
        return
    from bus_sim.live.replay_feed import ReplayFeed
    from bus_sim.live.server import LiveServer

    feed = ReplayFeed(args.log, speed=speed, start=args.start, stop=args.stop)
    playback = feed.playback_range()
    _warn_if_open(address, tls is not None)
    server = LiveServer(
        address, name=f"replay {args.log}", playback_range=playback, tls=tls, wait_s=wait
    )
    feed.attach(server)
    try:
        _announce(server, wait)
        yield feed
    finally:
        server.stop()
