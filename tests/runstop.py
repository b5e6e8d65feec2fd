"""Stop a command just before it would start a run (tests import this module: pytest puts
tests/ on the path): the option checks before it are what the test judges."""

from __future__ import annotations


class RunStarted(Exception):
    """The run, or a node's bus, was reached: every option check before it passed."""


def block_runs(monkeypatch, reference: bool = False) -> None:
    """Make ``bus_sim.runners.run`` and ``bess-hil node``'s bus opening raise
    :class:`RunStarted` (and the reference runner too, with ``reference``)."""
    import bus_sim.reference.runner
    import bus_sim.runners
    from bus_sim.cli import node_cmd

    def started(*_a, **_k):
        raise RunStarted

    monkeypatch.setattr(bus_sim.runners, "run", started)
    monkeypatch.setattr(node_cmd, "open_bus_from_args", started)
    if reference:
        monkeypatch.setattr(bus_sim.reference.runner, "simulate", started)
        monkeypatch.setattr(bus_sim.reference.runner, "simulate_all", started)
