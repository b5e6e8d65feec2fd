"""The channel name a run logs, and the bus channel its frames travel on.

A run's log names one CAN channel: its topic ``/can/<channel>``, every frame's ``channel`` and
the ``run`` metadata. With no ``-c`` that name is :data:`DEFAULT_CHANNEL` (``bess0``), fixed, so
two runs of one scenario with default options write byte-identical logs; python-can reads its
trailing digit as channel number 0, which BLF and ASC store as channel 1, and it is short enough
for can-utils (``canplayer`` takes interface names of up to 15 characters).

On python-can's in-process ``virtual`` interface every bus opened on one channel name shares
the traffic of that name in the whole process, so the frames travel on a private channel of the
run (:func:`run_channels`): runs in threads of one process never share a bus, while the logged
name stays the fixed one. Other interfaces use the channel as given (default ``can0``).
"""

from __future__ import annotations

import uuid

#: Logged channel name of a run on the default (virtual) bus.
DEFAULT_CHANNEL = "bess0"
#: Default channel of a hardware interface (socketcan and the like).
DEFAULT_HARDWARE_CHANNEL = "can0"


def run_channels(interface: str | None, channel: str | None) -> tuple[str, str]:
    """``(logged, transport)`` channel names of a run on ``interface``.

    ``channel`` given: both are ``channel``. Otherwise, on ``virtual`` (or no interface): the
    logged name is :data:`DEFAULT_CHANNEL` and the transport a fresh name private to this run;
    on any other interface both are :data:`DEFAULT_HARDWARE_CHANNEL`.
    """
    if channel is not None:
        return str(channel), str(channel)
    if interface in (None, "virtual"):
        return DEFAULT_CHANNEL, f"{DEFAULT_CHANNEL}-run-{uuid.uuid4().hex}"
    return DEFAULT_HARDWARE_CHANNEL, DEFAULT_HARDWARE_CHANNEL
