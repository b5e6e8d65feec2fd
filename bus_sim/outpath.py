"""Output files: checked before anything is written, written next to the target, renamed on finish.

:func:`check_output_path` refuses, in one line, a path whose directory is missing or is a file;
:func:`atomic_output` writes a file under :func:`partial_path` of its target and renames it to
the target only when it is complete, so an existing file there is never truncated by a failed
command; :func:`check_not_input` refuses an output that is one of the command's inputs under
another name (a symlink, a hard link, ``./x``), or whose partial file would be. The run log (:class:`bus_sim.mcaplog.writer.McapLog` with ``atomic=True``) follows the
same rule and keeps a failed run's partial log.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable, Iterator

from dbc.errors import BessHilError, LogFileError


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


def same_file(a: str, b: str) -> bool:
    """Whether paths ``a`` and ``b`` name one file: the same device and inode when both exist
    (symlinks followed, hard links found), else the same absolute, symlink-resolved path."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def check_not_input(
    out: str, inputs: Iterable[str], what: str = "", role: str = "the input"
) -> None:
    """Refuse in one line an output ``out`` that is one of ``inputs`` (compared as files, see
    :func:`same_file`), or whose :func:`partial_path`, written first, is one. ``role`` names
    what the others are in the message (``the input``, ``the run log``)."""
    label = f"{what} {out}" if what else out
    for name in inputs:
        if same_file(out, name):
            raise LogFileError(f"{label}: is {role} {name} (under another name); not overwritten")
        if same_file(partial_path(out), name):
            raise LogFileError(
                f"{label}: is written as {partial_path(out)} first, and that is {role} "
                f"{name}; rename it or choose another output"
            )


@contextlib.contextmanager
def atomic_output(path: str, what: str = "-o") -> Iterator[str]:
    """Yield the partial path to write; rename it to ``path`` when the block ends well.

    A failed write (``OSError``: full disk, permission) becomes one-line :class:`LogFileError`
    naming ``what`` and ``path``; the partial file is removed and ``path`` left as it was. A
    :class:`BessHilError` from the block (a bad input, already one line) passes unchanged.
    """
    check_output_path(path, what)
    tmp = partial_path(path)
    if os.path.isdir(tmp) and not os.path.islink(tmp):
        raise LogFileError(f"{what} {path}: its partial file {tmp} is a directory")
    if os.path.islink(tmp):  # a stale partial of ours: never write through a link
        try:
            os.remove(tmp)
        except OSError as exc:
            raise LogFileError(f"{what} {path}: cannot remove {tmp}: {exc.strerror}") from None
    try:
        yield tmp
        os.replace(tmp, path)
    except BessHilError:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise LogFileError(f"{what} {path}: cannot write: {exc.strerror or exc}") from exc
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise
