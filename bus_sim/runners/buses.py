"""Setting up a run: buses (python-can errors as one line, options for child processes), the
log's run record, the progress bar."""

from __future__ import annotations

from typing import Any

import can

from bms_node.errors import BusError


def open_bus(interface: str, channel: str, **kwargs: Any) -> can.BusABC:
    """``can.Bus`` with python-can's errors turned into one-line :class:`BusError`."""
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanError, ValueError, OSError, ImportError, TypeError) as exc:
        raise BusError(f"cannot open {interface} bus on channel {channel!r}: {exc}") from exc


def bus_cli_args(interface: str, channel: str, bus_kwargs: dict[str, Any]) -> list[str]:
    """python-can options of ``bess-hil node``/``sim`` for this bus."""
    args = ["-i", interface, "-c", channel]
    kwargs = dict(bus_kwargs)
    if kwargs.pop("fd", False):
        args.append("--fd")
    if "bitrate" in kwargs:
        args += ["-b", str(kwargs.pop("bitrate"))]
    if kwargs:
        args += ["--bus-kwargs", *(f"{k}={v!r}" for k, v in kwargs.items())]
    return args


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
