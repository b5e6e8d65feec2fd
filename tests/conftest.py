"""Shared fixtures: every test must close the virtual buses and join the threads it starts."""

from __future__ import annotations

import threading
import time

import pytest


def _open_virtual_channels() -> dict[object, int]:
    try:
        from can.interfaces import virtual
    except ImportError:  # pragma: no cover - python-can is a dependency
        return {}
    with virtual.channels_lock:
        open_channels: dict[object, int] = {
            name: len(queues) for name, queues in virtual.channels.items()
        }
    from bus_sim.simbus import shared_channels

    open_channels.update({("simbus", name): n for name, n in shared_channels().items()})
    return open_channels


@pytest.fixture(autouse=True)
def private_state_dir(tmp_path_factory, monkeypatch):
    """SecOC epochs (dbc/secoc/freshness.py) go to a directory of the test session, never
    to the user's ~/.local/state/bess-hil; child processes inherit it through the environment."""
    monkeypatch.setenv("BESS_HIL_STATE_DIR", str(tmp_path_factory.getbasetemp() / "state"))


@pytest.fixture(autouse=True)
def no_leaked_bus_or_thread():
    """Fail the test that leaves a python-can virtual or simbus bus open or a thread running."""
    channels_before = _open_virtual_channels()
    threads_before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 2.0
    while True:
        leaked_threads = [
            t for t in threading.enumerate() if t not in threads_before and t.is_alive()
        ]
        channels_after = _open_virtual_channels()
        leaked_buses = {
            name: n - channels_before.get(name, 0)
            for name, n in channels_after.items()
            if n > channels_before.get(name, 0)
        }
        if not (leaked_threads or leaked_buses) or time.monotonic() > deadline:
            break
        time.sleep(0.02)
    problems = []
    if leaked_buses:
        problems.append(f"virtual buses left open: {leaked_buses}")
    if leaked_threads:
        problems.append(f"threads left running: {[t.name for t in leaked_threads]}")
    if problems:
        pytest.fail("; ".join(problems), pytrace=False)
