"""The one run loop of every clock: :func:`drive` (start, ticks, end of run) and :func:`end_tick`.

A clock (:mod:`bus_sim.core.lockstep`, :mod:`bus_sim.core.wireclock`,
:mod:`bus_sim.core.realtime`) writes its ticks as a generator that does one tick's work per
item and yields the tick's simulated time ``t_h`` (hours); :func:`drive` runs it. The end of a
run is here and nowhere else: a ``KeyboardInterrupt`` raised anywhere inside a tick (Ctrl-C,
or a signal the caller turns into one) ends the run as *interrupted*, the engine is finished
(:meth:`bus_sim.core.engine.TickEngine.finish`: counts, wall time, the end of the run sent to
node processes with its reason, completed, interrupted or an error, fault layer closed) whatever
happened, and the progress line is closed at the last finished tick.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from bus_sim.core.bootup import RUN_COMPLETED, RUN_ERROR, RUN_INTERRUPTED
from bus_sim.core.engine import TickEngine
from bus_sim.core.result import BusRunResult
from bus_sim.progress import Progress


def drive(engine: TickEngine, progress: Progress | None, ticks: Iterable[float]) -> BusRunResult:
    """Run the clock's ``ticks`` on ``engine``; returns the engine's result.

    ``ticks``: one item per finished tick, its time ``t_h`` (the progress line follows it).
    """
    result = engine.result
    engine.start()
    ended = RUN_ERROR  # what the end of the run (RunEnd, node processes) tells the nodes
    try:
        for t_h in ticks:
            if progress is not None:
                progress.update(t_h, result.frames)
        ended = RUN_COMPLETED
    except KeyboardInterrupt:
        result.interrupted = True
        ended = RUN_INTERRUPTED
    finally:
        engine.finish(ended)
    if progress is not None:
        progress.close(max(result.ticks - 1, 0) * engine.dt_h, result.frames)
    return result


def end_tick(engine: TickEngine, tick: int, t_h: float, load: np.ndarray, alive: np.ndarray):
    """The end of a lockstep tick: log the ground truth, advance the plant one period with
    the held set-points, count the tick."""
    engine.truth(tick, t_h, load, alive)
    engine.advance(engine.dt_h)
    engine.result.ticks = tick + 1
