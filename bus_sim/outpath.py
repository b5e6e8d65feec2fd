"""Output files: checked before anything is written, written next to the target, renamed on finish.

:func:`check_output_path` refuses, in one line, a path whose directory is missing or is a file;
:func:`atomic_output` writes a file under :func:`partial_path` of its target and renames it to
the target only when it is complete, so an existing file there is never truncated by a failed
command. The run log (:class:`bus_sim.mcaplog.writer.McapLog` with ``atomic=True``) follows the
same rule and keeps a failed run's partial log.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

from bms_node.errors import LogFileError


def partial_path(path: str) -> str:
    """Where an atomic log is written until it is finished: ``runs/x.mcap`` ->
    ``runs/x.partial.mcap`` (same directory, so the rename is atomic; same suffix, so a
    partial log opens like a finished one)."""
    head, tail = os.path.split(path)
    stem, dot, suffix = tail.rpartition(".")
    name = f"{stem}.partial.{suffix}" if dot and stem else f"{tail}.partial"
    return os.path.join(head, name)


def check_output_path(path: str, what: str = "") -> None:
    """Raise one-line :class:`LogFileError` if ``path`` cannot be a file we write: its
    directory missing or not a directory (``-o somefile/x.mcap``), or the path a directory.
    Permission and file-system problems (``/proc``, read-only, full) show when the file is
    created or written; the target is never touched before the new file is complete."""
    label = f"{what} {path}" if what else path
    head = os.path.dirname(path) or "."
    if os.path.isdir(path):
        raise LogFileError(f"{label}: is a directory")
    if not os.path.exists(head):
        up = head
        while up and not os.path.exists(up):
            up = os.path.dirname(up)
        if up and not os.path.isdir(up):
            raise LogFileError(f"{label}: {up} is a file, not a directory")
        raise LogFileError(f"{label}: directory {head} does not exist")
    if not os.path.isdir(head):
        raise LogFileError(f"{label}: {head} is a file, not a directory")


@contextlib.contextmanager
def atomic_output(path: str, what: str = "-o") -> Iterator[str]:
    """Yield the partial path to write; rename it to ``path`` when the block ends well.

    A failed write (``OSError``: full disk, permission) becomes one-line :class:`LogFileError`
    naming ``what`` and ``path``; the partial file is removed and ``path`` left as it was.
    """
    check_output_path(path, what)
    tmp = partial_path(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise LogFileError(f"{what} {path}: cannot write: {exc.strerror or exc}") from exc
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise
