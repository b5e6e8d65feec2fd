"""The leak fixture itself: a test that leaks a bus must fail."""

from __future__ import annotations

import textwrap
from pathlib import Path

pytest_plugins = ["pytester"]


def test_fixture_fails_a_test_that_leaks_a_virtual_bus(pytester):
    pytester.makeconftest(Path(__file__).with_name("conftest.py").read_text())
    pytester.makepyfile(
        textwrap.dedent(
            """
            import can, threading

            KEEP = []

            def test_leaks_bus():
                KEEP.append(can.Bus(interface="virtual", channel="leak-test"))

            def test_leaks_thread():
                # blocks for good (a daemon: the process still exits), whatever the fixture's
                # deadline and the machine's load
                threading.Thread(target=threading.Event().wait, daemon=True).start()

            def test_clean():
                with can.Bus(interface="virtual", channel="clean-test"):
                    pass
            """
        )
    )
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider")
    # a fixture failure at teardown is an error on top of the test passing
    result.assert_outcomes(passed=3, errors=2)
    result.stdout.fnmatch_lines(["*virtual buses left open*", "*threads left running*"])
