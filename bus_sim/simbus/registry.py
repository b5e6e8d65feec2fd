"""Process-wide media by channel name, shared by the buses that open the same channel.

Like python-can's virtual interface: the first :class:`SimBus` that opens a channel without
its own ``medium=`` creates the medium (with that bus's medium settings), the others join
it, and the last one to shut down removes it. A run that must not share a bus with anything
else in the process creates a private :class:`~bus_sim.simbus.Medium` and passes it instead.
"""

from __future__ import annotations

import threading

from .medium import Medium, MediumError
from .port import Port

_media: dict[str | int, Medium] = {}
_lock = threading.Lock()


def open_shared(channel: str | int, port: Port, **settings) -> Medium:
    """Attach a bus's ``port`` to the shared medium of ``channel``, created with ``settings`` if it
    is not open (default ``clock="sim"``: free-running, no driver needed); settings given
    for a medium that is already open must agree with it."""
    with _lock:
        medium = _media.get(channel)
        if medium is None:
            medium = Medium(channel, **{"clock": "sim", **settings})
            _media[channel] = medium
        else:
            for name, value in settings.items():
                if getattr(medium, name) != value:
                    raise MediumError(
                        f"simbus channel {channel!r} is open with "
                        f"{name}={getattr(medium, name)!r}, not {value!r}"
                    )
        medium.attach(port)
        return medium


def release(medium: Medium, port: Port) -> None:
    """Detach a bus's ``port``; remove ``medium`` from the registry when no bus is left on it."""
    with _lock:
        if medium.detach(port) == 0 and _media.get(medium.channel) is medium:
            del _media[medium.channel]


def shared_channels() -> dict[str | int, int]:
    """Open shared channels and the number of buses on each (for leak checks)."""
    with _lock:
        return {name: len(m.buses) for name, m in _media.items()}


def shared_medium(channel: str | int) -> Medium | None:
    """The shared medium of ``channel`` if some bus has it open."""
    with _lock:
        return _media.get(channel)
