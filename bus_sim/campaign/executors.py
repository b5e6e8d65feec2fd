"""Where the points run: this process, a local process pool, or a Dask distributed cluster.

Each executor yields ``(task, row)`` as points complete, in completion order; the row of a
task does not depend on the executor (:func:`bus_sim.campaign.task.run_point`). Closing the
generator (an interrupt) cancels the points not started and leaves the cluster running.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

from bms_node.errors import BessHilError
from bus_sim.campaign.points import Task
from bus_sim.campaign.task import run_point

Result = tuple[Task, dict[str, Any]]


def default_workers() -> int:
    """All cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def serial(tasks: Sequence[Task]) -> Iterator[Result]:
    """One point after the other in this process."""
    for task in tasks:
        yield task, run_point(task)


def local_pool(tasks: Sequence[Task], workers: int) -> Iterator[Result]:
    """A pool of ``workers`` fresh processes (spawned: nothing inherited but the task)."""
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
    finished = False
    try:
        futures = {pool.submit(run_point, task): task for task in tasks}
        for future in as_completed(futures):
            yield futures[future], future.result()
        finished = True
    finally:
        pool.shutdown(wait=finished, cancel_futures=True)


def dask(tasks: Sequence[Task], address: str) -> Iterator[Result]:
    """The points as Dask futures on the cluster whose scheduler is at ``address``."""
    from bus_sim.optional import require

    require("distributed", "bess-hil[campaign]", "--scheduler (a Dask cluster)")
    from distributed import Client
    from distributed import as_completed as dask_completed

    try:
        client = Client(address, timeout="10s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise BessHilError(f"--scheduler {address}: cannot connect: {exc}") from exc
    try:
        futures = client.map(run_point, list(tasks), pure=False)
        by_key = {f.key: t for f, t in zip(futures, tasks)}
        for future in dask_completed(futures, loop=client.loop):
            yield by_key[future.key], future.result()
    finally:
        client.close()


def execute(
    tasks: Sequence[Task], *, workers: int | None = None, scheduler: str | None = None
) -> Iterator[Result]:
    """Run ``tasks`` on Dask (``scheduler``), in this process (``workers=1``) or on a pool."""
    if scheduler:
        return dask(tasks, scheduler)
    if workers is not None and workers < 1:
        raise BessHilError(f"--workers {workers}: must be at least 1")
    workers = workers or default_workers()
    if workers == 1 or len(tasks) <= 1:
        return serial(tasks)
    return local_pool(tasks, min(workers, len(tasks)))
