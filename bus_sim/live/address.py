"""``--live [HOST:]PORT``: where the live view listens, parsed and checked in one line."""

from __future__ import annotations

import argparse
import ipaddress
from dataclasses import dataclass

#: Where the live view listens when ``--live`` names a port only.
DEFAULT_HOST = "127.0.0.1"


@dataclass(frozen=True)
class LiveAddress:
    host: str
    port: int  # 0: the system picks a free port

    @property
    def loopback(self) -> bool:
        """Only this machine can connect (127.0.0.0/8, ::1 or ``localhost``)."""
        if self.host == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False

    def url(self, port: int | None = None, tls: bool = False) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{'wss' if tls else 'ws'}://{host}:{self.port if port is None else port}"

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{host}:{self.port}"


def parse_live_address(text: str) -> LiveAddress:
    """``PORT``, ``HOST:PORT`` or ``[IPv6]:PORT``; PORT 0..65535 (0: a free port)."""
    raw = text.strip()
    host, port_text = DEFAULT_HOST, raw
    if raw.startswith("["):
        inside, sep, rest = raw[1:].partition("]")
        if not sep or not rest.startswith(":") or not inside:
            raise argparse.ArgumentTypeError(f"{text!r}: expected [IPV6]:PORT")
        host, port_text = inside, rest[1:]
    elif ":" in raw:
        host, _, port_text = raw.rpartition(":")
        if not host or ":" in host:
            raise argparse.ArgumentTypeError(
                f"{text!r}: expected [HOST:]PORT (an IPv6 host in brackets: [::1]:8765)"
            )
    try:
        port = int(port_text, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: the port {port_text!r} is not a number (0: a free port)"
        ) from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: port {port} is outside 0..65535")
    return LiveAddress(host, port)
