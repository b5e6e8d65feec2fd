"""Child processes that take Ctrl-C (tests import this module: pytest puts tests/ on the path)."""

from __future__ import annotations

import signal


def default_sigint() -> None:
    """``preexec_fn`` for a child the test interrupts (SIGINT, ``_thread.interrupt_main``).

    A shell without job control starts a background job (``bash .ci/run &``) with SIGINT
    ignored, every descendant inherits that, and a Python started with SIGINT ignored installs
    no KeyboardInterrupt handler: the child would never see the test's Ctrl-C.
    """
    signal.signal(signal.SIGINT, signal.SIG_DFL)
