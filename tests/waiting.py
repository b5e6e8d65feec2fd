"""Waiting on a condition instead of sleeping and hoping (tests import this module: pytest puts
tests/ on the path).

Tests outside ``@pytest.mark.wallclock`` run in parallel on a loaded machine, where any fixed
sleep can be too short. They wait for the condition itself, polled, with a deadline far above
what it takes (the deadline only bounds a hang; a passing test never waits for it).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

#: The deadline of a wait, s: generous, a bound on a hang, not a timing assertion.
DEADLINE_S = 30.0


def wait_until(
    condition: Callable[[], object],
    what: str,
    timeout_s: float = DEADLINE_S,
    poll_s: float = 0.005,
) -> None:
    """Return as soon as ``condition()`` is true; fail naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout_s:g} s: {what}")
        time.sleep(poll_s)


def blocked_in(thread_id: int | None, function: str) -> bool:
    """Thread ``thread_id`` waits inside ``function``: that function is its innermost Python
    frame (blocked in a C call such as ``SimpleQueue.get``) or called a ``threading`` wait."""
    frame = sys._current_frames().get(thread_id) if thread_id is not None else None
    if frame is None or frame.f_code.co_name not in (function, "wait"):
        return False
    while frame is not None:
        if frame.f_code.co_name == function:
            return True
        frame = frame.f_back
    return False


def process_sleeping(pid: int) -> bool:
    """The main thread of process ``pid`` is blocked in a system call (Linux: state S)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            stat = fh.read()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] == "S"
