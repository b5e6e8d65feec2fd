"""Where the points run: this process, a local process pool, or a Dask distributed cluster.

Each executor yields ``(task, row)`` as points complete, in completion order; the row of a
task does not depend on the executor (:func:`bus_sim.campaign.task.run_point`). Closing the
generator (an interrupt) cancels the points not started and leaves the cluster running.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

from bus_sim.campaign.points import Task
from bus_sim.campaign.task import run_point
from dbc.errors import BessHilError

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


#: How long ``--scheduler`` waits to reach the scheduler (the TCP connect, then Dask's own
#: handshake each), s.
CONNECT_TIMEOUT_S = 5.0
#: Schemes whose location is HOST:PORT, reached over TCP (checked with a plain connect first).
_TCP_SCHEMES = ("tcp", "tls", "ws", "wss")


def check_scheduler(address: str) -> tuple[str, str, int | None]:
    """``(scheme, host, port)`` of a ``--scheduler`` address in Dask's form (``tcp://HOST:PORT``,
    ``HOST:PORT`` meaning tcp, ``tls://``, ``ws://``, ...); a one-line :class:`BessHilError`
    for one Dask would not take, before anything connects. ``port`` is None for a scheme
    that has none (``inproc://``, ``ucx://``: left to Dask)."""
    from bus_sim.optional import require

    require("distributed", "bess-hil[campaign]", "--scheduler (a Dask cluster)")
    from distributed.comm.addressing import parse_address, parse_host_port

    form = "give the scheduler as tcp://HOST:PORT (e.g. tcp://127.0.0.1:8786)"
    if not isinstance(address, str) or not address.strip() or address != address.strip():
        raise BessHilError(f"--scheduler {address!r}: {form}")
    try:
        scheme, location = parse_address(address)
    except (TypeError, ValueError) as exc:
        raise BessHilError(f"--scheduler {address!r}: {exc}; {form}") from None
    if scheme not in _TCP_SCHEMES:
        from distributed.comm.registry import backends

        if scheme not in backends:
            raise BessHilError(f"--scheduler {address!r}: unknown transport {scheme}://; {form}")
        return scheme, location, None
    try:
        host, port = parse_host_port(location)
    except (TypeError, ValueError) as exc:
        raise BessHilError(f"--scheduler {address!r}: {exc}; {form}") from None
    if not host or not 0 < int(port) < 65536:
        raise BessHilError(f"--scheduler {address!r}: no host or a port outside 1..65535; {form}")
    return scheme, host, int(port)


def _reachable(address: str, host: str, port: int) -> None:
    """A plain TCP connect to the scheduler, bounded by :data:`CONNECT_TIMEOUT_S` (Dask's own
    connect retries a refused port until its timeout)."""
    import socket

    try:
        socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        why = "timed out" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
        raise BessHilError(
            f"--scheduler {address}: cannot connect to {host}:{port}: {why}"
            f" (within {CONNECT_TIMEOUT_S:g} s)"
        ) from None


def dask(tasks: Sequence[Task], address: str) -> Iterator[Result]:
    """The points as Dask futures on the cluster whose scheduler is at ``address``."""
    scheme, host, port = check_scheduler(address)
    from distributed import Client
    from distributed import as_completed as dask_completed

    if port is not None:
        _reachable(address, host, port)
    # a Client whose start failed closes itself at exit, waiting out twice its timeout (20 s
    # before): made in two steps, so that one is at hand to close at once
    client = Client.__new__(Client)
    try:
        Client.__init__(client, address, timeout=f"{CONNECT_TIMEOUT_S:g}s", set_as_default=False)
    except Exception as exc:  # noqa: BLE001 - anything at that address but a scheduler
        with contextlib.suppress(Exception):
            client.close(timeout=1)
        why = " ".join(str(exc).split())[:200] or type(exc).__name__
        hint = " (is a Dask scheduler listening there?)" if port is not None else ""
        raise BessHilError(f"--scheduler {address}: cannot connect{hint}: {why}") from None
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
    if scheduler is not None:
        check_scheduler(scheduler)  # a malformed address fails here, before any point
        return dask(tasks, scheduler)
    if workers is not None and workers < 1:
        raise BessHilError(f"--workers {workers}: must be at least 1")
    workers = workers or default_workers()
    if workers == 1 or len(tasks) <= 1:
        return serial(tasks)
    return local_pool(tasks, min(workers, len(tasks)))
