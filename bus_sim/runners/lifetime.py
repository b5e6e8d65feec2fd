"""Child processes that die with their parent: no process outlives its run.

:func:`die_with_parent` asks the Linux kernel (``prctl(PR_SET_PDEATHSIG)``, through ctypes) to
send the calling process a signal when its parent thread ends, whatever ended it (SIGKILL
included). Call it at the start of a child (``bess-hil node --die-with-parent``), or give
:func:`pdeathsig_preexec` as the ``preexec_fn`` of :class:`subprocess.Popen` for a child that is
not ours (the python-can-remote server, a ZeroMQ broker).

Both check :func:`os.getppid` after arming: a parent that died before the request was made
does not trigger the signal, so the child ends itself at once. Off Linux the request is not
available (:func:`die_with_parent` returns False); ``bess-hil node`` then polls its parent id
(:class:`ParentWatch`) and the nodes' Sync-silence rule stops their transmissions
(:mod:`dbc.nmt`).

The kernel sends the signal when the *thread* that forked the child ends; the runners start
their children from the main thread.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import shutil
import signal
import sys
import tempfile

#: prctl option: signal on parent death (linux/prctl.h).
PR_SET_PDEATHSIG = 1


def _prctl():
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError:
        return None
    return getattr(libc, "prctl", None)


def die_with_parent(sig: int = signal.SIGTERM, expected_parent: int | None = None) -> bool:
    """Have the kernel send ``sig`` to this process when its parent dies (Linux).

    ``expected_parent``: the parent's pid as the parent knew it (default: the current parent);
    when the parent is already gone, ``sig`` is raised at once. Returns False where the
    request is not available (not Linux, no libc) or was refused.
    """
    parent = os.getppid() if expected_parent is None else expected_parent
    prctl = _prctl()
    if prctl is None:
        return False
    if prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        return False
    if os.getppid() != parent:  # died before the request: the kernel will not signal
        os.kill(os.getpid(), sig)
    return True


def pdeathsig_preexec(sig: int = signal.SIGKILL):
    """A ``preexec_fn`` for :class:`subprocess.Popen`: the child gets ``sig`` when the
    process that starts it dies (SIGKILL by default: a server that is not ours may ignore
    SIGTERM)."""
    parent = os.getpid()

    def preexec() -> None:
        die_with_parent(sig, parent)

    return preexec


class ParentWatch:
    """The portable check: has this process's parent changed since it started (it died and
    the process was re-parented)?"""

    def __init__(self) -> None:
        self.parent = os.getppid()

    def parent_gone(self) -> bool:
        return os.getppid() != self.parent


def run_tmpdir(prefix: str) -> tempfile.TemporaryDirectory:
    """A private temporary directory of this run, named ``<prefix><pid>-<random>``.

    A run killed by SIGKILL cannot remove its directory (the node processes' stderr files,
    the ipc:// socket files of its ZeroMQ proxy): the next run removes every
    ``<prefix><pid>-*`` directory whose process is gone before it makes its own
    (:func:`remove_stale_tmpdirs`). Use it as a context manager.
    """
    remove_stale_tmpdirs(prefix)
    return tempfile.TemporaryDirectory(prefix=f"{prefix}{os.getpid()}-")


def remove_stale_tmpdirs(prefix: str, root: str | None = None) -> list[str]:
    """Remove the ``<prefix><pid>-*`` directories under ``root`` (default: the temporary
    directory) of processes that no longer run; returns their paths."""
    root = tempfile.gettempdir() if root is None else root
    removed: list[str] = []
    try:
        names = os.listdir(root)
    except OSError:
        return removed
    for name in names:
        if not name.startswith(prefix):
            continue
        pid_text, sep, _ = name[len(prefix) :].partition("-")
        if not sep or not pid_text.isdigit() or _running(int(pid_text)):
            continue
        path = os.path.join(root, name)
        if os.path.isdir(path) and not os.path.islink(path):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True
