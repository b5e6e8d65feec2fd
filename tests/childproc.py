"""Child processes the tests start and interrupt (tests import this module: pytest puts tests/ on the
path)."""

from __future__ import annotations

import signal


def default_sigint() -> None:
    """``preexec_fn`` for a child the test interrupts (SIGINT, ``_thread.interrupt_main``).

    A shell without job control starts a background job (``bash .ci/run &``) with SIGINT
    ignored, every descendant inherits that, and a Python started with SIGINT ignored installs
    no KeyboardInterrupt handler: the child would never see the test's Ctrl-C.
    """
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def wait_for_partial_log(log, timeout_s: float = 60.0, poll_s: float = 0.1) -> None:
    """Until a running ``bess-hil run`` has written to its log (under its partial name until
    the run is finished, bus_sim/outpath.py), at most ``timeout_s``."""
    import time
    from pathlib import Path

    from bus_sim.outpath import partial_path

    partial = Path(partial_path(str(log)))
    deadline = time.monotonic() + timeout_s
    while not (partial.exists() and partial.stat().st_size > 0) and time.monotonic() < deadline:
        time.sleep(poll_s)
