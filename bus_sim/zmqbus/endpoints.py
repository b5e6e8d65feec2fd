"""How one channel string names the proxy's two endpoints.

A ZeroMQ bus publishes to one endpoint of the proxy (its XSUB socket) and subscribes at the
other (its XPUB socket). The channel string names both:

``ipc://PATH``
    publish at ``ipc://PATH.pub``, subscribe at ``ipc://PATH.sub`` (two Unix sockets; one
    host). ``bess-hil run --processes`` uses ``ipc://<private temporary directory>/bus``.
``tcp://HOST:PORT``
    publish at ``tcp://HOST:PORT``, subscribe at ``tcp://HOST:PORT+1`` (across hosts: the
    broker's host opens both ports). The broker may bind ``tcp://*:PORT`` (every interface);
    buses connect to the broker host's name or address.
``PUB_ENDPOINT,SUB_ENDPOINT``
    the two endpoints given explicitly (any ZeroMQ transports).
``NAME`` (no ``://``)
    ``ipc://<temporary directory>/bess-hil-zmq/NAME`` (a named bus on this host, as
    ``bess-hil broker bess0`` and ``-i zmq -c bess0``).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass

#: Longest ipc:// path of a Unix socket (sun_path is 108 bytes with its NUL).
MAX_IPC_PATH = 107


class ChannelError(ValueError):
    """A channel string that names no pair of endpoints (the message says why)."""


@dataclass(frozen=True)
class Endpoints:
    channel: str  # as given
    pub: str  # buses publish here (the proxy's XSUB binds it)
    sub: str  # buses subscribe here (the proxy's XPUB binds it)

    def ipc_paths(self) -> list[str]:
        """The socket files of ipc:// endpoints (to remove after the broker); an abstract
        socket (``ipc://@NAME``, Linux) has no file and is not listed."""
        paths = [e[len("ipc://") :] for e in (self.pub, self.sub) if e.startswith("ipc://")]
        return [p for p in paths if p and not p.startswith("@")]


def lock_path(socket_path: str) -> str:
    """The lock file of a broker serving the ipc:// socket file ``socket_path`` (next to it,
    holding the broker's pid; :mod:`bus_sim.zmqbus.broker`)."""
    return socket_path + ".lock"


def named_dir() -> str:
    """The directory of named (``NAME``) channels."""
    return os.path.join(tempfile.gettempdir(), "bess-hil-zmq")


def endpoints(channel: str) -> Endpoints:
    """The two endpoints ``channel`` names (see the module docstring); :class:`ChannelError`
    for a malformed one."""
    if not isinstance(channel, str) or not channel.strip():
        raise ChannelError(f"channel {channel!r}: give ipc://PATH, tcp://HOST:PORT or a name")
    channel = channel.strip()
    if "," in channel:
        parts = [p.strip() for p in channel.split(",")]
        if len(parts) != 2 or not all("://" in p for p in parts):
            raise ChannelError(f"channel {channel!r}: PUB_ENDPOINT,SUB_ENDPOINT expected")
        return Endpoints(channel, parts[0], parts[1])
    if "://" not in channel:
        if "/" in channel:
            raise ChannelError(f"channel {channel!r}: a name has no '/' (or give ipc://PATH)")
        return _ipc(channel, os.path.join(named_dir(), channel))
    scheme, _, rest = channel.partition("://")
    if scheme == "ipc":
        if not rest:
            raise ChannelError(f"channel {channel!r}: ipc:// needs a path")
        return _ipc(channel, rest)
    if scheme == "tcp":
        host, sep, port = rest.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65535:
            raise ChannelError(
                f"channel {channel!r}: tcp://HOST:PORT with a port of 1..65534 expected "
                "(PORT and PORT+1 are used)"
            )
        return Endpoints(channel, f"tcp://{host}:{port}", f"tcp://{host}:{int(port) + 1}")
    raise ChannelError(f"channel {channel!r}: transport {scheme}:// not supported (ipc, tcp)")


def _ipc(channel: str, path: str) -> Endpoints:
    if len(path) + 4 > MAX_IPC_PATH:
        raise ChannelError(
            f"channel {channel!r}: ipc path longer than {MAX_IPC_PATH - 4} characters"
        )
    return Endpoints(channel, f"ipc://{path}.pub", f"ipc://{path}.sub")


def private_channel(directory: str) -> str:
    """The channel of a run's own broker in ``directory`` (a private temporary directory)."""
    return f"ipc://{os.path.join(directory, 'bus')}"
