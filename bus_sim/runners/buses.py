"""Setting up a run: buses (python-can errors as one line, options for child processes), the
log's run record, the progress bar."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import can
from can.typechecking import BitTimingDict, BitTimingFdDict

from dbc.errors import BusError


@runtime_checkable
class LossCountingBus(Protocol):
    """A bus that counts the frames it lost (the zmq bus, :class:`bus_sim.zmqbus.bus.ZmqBus`):
    ``isinstance(bus, LossCountingBus)`` is true for a bus with ``frames_lost`` and
    ``summary``."""

    @property
    def frames_lost(self) -> int: ...

    def summary(self) -> str: ...


def open_bus(interface: str, channel: str, **kwargs: Any) -> can.BusABC:
    """``can.Bus`` with python-can's errors turned into one-line :class:`BusError`."""
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanError, ValueError, OSError, ImportError, TypeError) as exc:
        raise BusError(f"cannot open {interface} bus on channel {channel!r}: {exc}") from exc


#: python-can's flag for an inverted filter (``ID~MASK``).
CAN_INV_FILTER = 0x20000000


def bus_cli_args(interface: str, channel: str, bus_kwargs: dict[str, Any]) -> list[str]:
    """python-can options of ``bess-hil node``/``sim`` for this bus."""
    return config_cli_args({"interface": interface, "channel": channel, **bus_kwargs})


def config_cli_args(config: dict[str, Any]) -> list[str]:
    """The options that give ``config`` back (for the ``bess-hil node`` processes of a run)."""
    rest = dict(config)
    out: list[str] = []
    for key, flag in (("interface", "-i"), ("channel", "-c"), ("bitrate", "-b")):
        if rest.get(key) is not None:
            out += [flag, str(rest.pop(key))]
    if rest.pop("fd", False):
        out.append("--fd")
    if rest.get("data_bitrate") is not None:
        out += ["--data-bitrate", str(rest.pop("data_bitrate"))]
    timing = rest.pop("timing", None)
    if timing is not None:
        keys = BitTimingFdDict if isinstance(timing, can.BitTimingFd) else BitTimingDict
        out += ["--timing", *(f"{k}={getattr(timing, k)}" for k in keys.__annotations__)]
    filters = rest.pop("can_filters", None)
    if filters:
        out.append("--filter")
        for f in filters:
            can_id, mask = int(f["can_id"]), int(f["can_mask"])
            if can_id & CAN_INV_FILTER:
                out.append(f"{can_id & ~CAN_INV_FILTER:x}~{mask:x}")
            else:
                out.append(f"{can_id:x}:{mask:x}")
    if rest:
        out += ["--bus-kwargs", *(f"{k}={v}" for k, v in rest.items())]
    return out


def run_info(scenario, interface: str, channel: str, mode: str, kind: str, realtime=None) -> dict:
    """The ``run`` metadata record of the log."""
    info = {
        "interface": interface,
        "channel": channel,
        "mode": mode,
        "estimator": kind,
        "period_s": scenario.timing.period_s,
    }
    if realtime is not None:
        info["time_scale"] = realtime.time_scale
        info["cycle_ms"] = realtime.cycle_s * 1e3
    return info


def progress_bar(progress, scenario):
    """The run's progress display: one given by the caller (an object with ``update(t_h,
    frames)`` and ``close(t_h, frames)``, e.g. the command line's), a new
    :class:`bus_sim.progress.Progress` for ``True``, or None."""
    if progress is None or progress is False:
        return None
    if progress is True:
        from bus_sim.progress import Progress

        return Progress(scenario.timing.duration_h, scenario.name)
    return progress
