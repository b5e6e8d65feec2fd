"""Exception hierarchy of bess-hil, at the bottom of the package tree (it imports nothing).

Every error mixes in the builtin it resembles (``ValueError``, ``OSError``), in the manner of
python-can's ``CanOperationError``, so callers can catch either. The command line turns any
:class:`BessHilError` into one line on stderr and its ``exit_code`` (2; a run cut short: 3).
Every one survives :mod:`pickle` (a worker process of a campaign raises it in its parent).

The tree (the classes outside this module subclass one of its classes; ``tests/test_errors.py``
holds this tree to the code)::

    BessHilError
     +-- ScenarioError (ValueError)            a scenario file is malformed
     +-- CodecError (ValueError)               a frame cannot be encoded or decoded
     |    +-- EncodeError
     |    +-- DecodeError                      a received frame was rejected (``kind``)
     +-- DbcError (ValueError)                 the DBC file does not match the code
     +-- BusError (OSError)                    a CAN bus cannot be opened or used
     +-- LogFileError (OSError)                a log file cannot be read
     |    +-- bus_sim.logs.log_trace.NoCompleteTick
     +-- RunError (RuntimeError)               a run could not be completed (exit 3)
     +-- KeyFileError (OSError)                a SecOC key file is unusable
     +-- ResourceError (MemoryError)           a job needs more than the machine has
     +-- dbc.textfile.InputFileError (OSError)             an input file that is not read
     +-- bus_sim.busload.BusLoadError (ValueError)         a bus-load question with no answer
     +-- bus_sim.optional.MissingPackageError              an optional package is missing
     +-- bus_sim.simbus.medium.MediumError (ValueError)    a simulated medium cannot be set up
     +-- bus_sim.simbus.faults.WireFaultError (ValueError) a wire fault cannot be set up
     +-- bus_sim.core.realtime.RealtimeOptionError (ValueError)
     +-- bus_sim.core.bootup.DuplicateNodeError (RuntimeError)
     +-- bus_sim.tools.replay.ReplayOptionError (ValueError)
     +-- bus_sim.campaign.table.TableError (ValueError)
     +-- bus_sim.live.server.LiveServerError           the live view's server cannot start
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "BessHilError",
    "BusError",
    "CodecError",
    "DbcError",
    "DecodeError",
    "EncodeError",
    "KeyFileError",
    "LogFileError",
    "ResourceError",
    "RunError",
    "ScenarioError",
]


_HEAP_TYPE = 1 << 9  # Py_TPFLAGS_HEAPTYPE: a class made by a class statement


def _rebuild(cls: type[BaseException], args: tuple[Any, ...], state: dict[str, Any]):
    """An exception from its ``args`` and attributes without calling its ``__init__`` (whose
    parameters are not its ``args``): what :meth:`BessHilError.__reduce__` pickles."""
    base: type = cls
    while base.__flags__ & _HEAP_TYPE:  # the builtin whose __new__ lays the object out
        parent = base.__base__
        assert parent is not None  # only ``object`` has none, and it is no heap type
        base = parent
    exc = base.__new__(cls, *args)
    exc.args = args
    exc.__dict__.update(state)
    return exc


class BessHilError(Exception):
    """Base class of all bess-hil errors."""

    exit_code: int = 2

    def __reduce__(self):
        return (_rebuild, (type(self), self.args, dict(self.__dict__)))


class ScenarioError(BessHilError, ValueError):
    """A scenario file is malformed: names the file, the field and the reason."""

    def __init__(self, file: str, field: str, reason: str) -> None:
        self.file = file
        self.field = field
        self.reason = reason
        super().__init__(f"{file}: {field}: {reason}")


class CodecError(BessHilError, ValueError):
    """A CAN frame could not be encoded or decoded."""

    def __init__(self, frame_id: int | None, reason: str) -> None:
        self.frame_id = frame_id
        self.reason = reason
        where = f"frame 0x{frame_id:03X}" if frame_id is not None else "frame"
        super().__init__(f"{where}: {reason}")


class EncodeError(CodecError):
    """A value could not be put into a frame (out of range, unknown signal, ...)."""


class DecodeError(CodecError):
    """A received frame was rejected; ``kind`` is a countable :class:`DropReason` value."""

    def __init__(self, frame_id: int | None, kind: str, reason: str) -> None:
        self.kind = kind
        super().__init__(frame_id, reason)


class DbcError(BessHilError, ValueError):
    """The DBC file is missing, unreadable or does not match what the code expects."""


class BusError(BessHilError, OSError):
    """A CAN bus could not be opened or used (unknown interface, missing channel, ...)."""


class LogFileError(BessHilError, OSError):
    """A log file is missing, truncated or not in a format we read."""


class RunError(BessHilError, RuntimeError):
    """A run could not be completed (node process died, lockstep timeout, ...): exit code 3,
    as a run that ended before its last planned tick (README "Exit codes")."""

    exit_code = 3


class KeyFileError(BessHilError, OSError):
    """A SecOC key file is missing, readable by group/other, or holds a malformed key."""


class ResourceError(BessHilError, MemoryError):
    """A job needs more than the machine has (memory for a horizon, ...): refused up front."""
