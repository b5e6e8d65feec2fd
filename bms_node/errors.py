"""Exception hierarchy of bess-hil.

Every error mixes in the builtin it resembles (``ValueError``, ``OSError``), in the manner of
python-can's ``CanOperationError``, so callers can catch either. The command line turns any
:class:`BessHilError` into one line on stderr and a non-zero exit code.
"""

from __future__ import annotations


class BessHilError(Exception):
    """Base class of all bess-hil errors."""

    exit_code: int = 2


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
