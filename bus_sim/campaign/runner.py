"""Run a campaign into its table, resuming: :func:`run_campaign`.

The points already in the table (same campaign digest, a verdict that is not an error) are not
run again; the others go to the executor, and every completed point is added to the table,
which is rewritten at most once a second and at the end (also on an interrupt), sorted by
point; each write goes to a partial file renamed over the table (bus_sim/campaign/table.py),
so the table on disk is always a complete one. A table written by another campaign, or by this
one before its file or its base scenario changed, or a damaged one (a row that is not one of
this campaign's points, a truncated row, a garbled cell), is refused in one line.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bus_sim.campaign.columns import columns as table_columns
from bus_sim.campaign.executors import execute
from bus_sim.campaign.points import Task, build_points
from bus_sim.campaign.spec import CampaignSpec
from bus_sim.campaign.table import (
    TableError,
    check_suffix,
    check_writable,
    read_table,
    write_table,
)
from bus_sim.outpath import check_output_path
from dbc.errors import BessHilError, LogFileError
from dbc.textfile import shown

#: Rewrite the table at most this often while points complete, s.
WRITE_EVERY_S = 1.0


@dataclass
class CampaignResult:
    total: int  # points of this run (the first --points of the campaign)
    skipped: int  # already in the table
    ran: int
    failed: int  # rows with verdict "error: ..."
    wall_s: float
    table: Path
    interrupted: bool = False


def _base_row(spec: CampaignSpec, task: Task) -> dict[str, Any]:
    return {
        "point": task.index,
        "key": task.key,
        **task.params,
        "replicate": task.replicate,
        "seed": task.seed,
        "mode": spec.mode,
        "campaign": spec.name,
        "digest": spec.digest,
    }


def _existing(
    spec: CampaignSpec, path: Path, cols: list[str], tasks: list[Task]
) -> list[dict[str, Any]]:
    """The rows of the table at ``path`` to keep (none when there is no table yet); a table
    of another campaign, or one whose rows are not this campaign's points, is refused."""
    if not os.path.lexists(path):
        return []
    try:
        have, rows = read_table(path)  # a damaged table is one line (bus_sim/campaign/table.py)
    except TableError as exc:
        raise TableError(f"-o {exc}") from None
    if have != cols:
        raise BessHilError(
            f"-o {shown(path)}: the table's columns are not this campaign's "
            f"({', '.join(c for c in have if c not in cols) or 'some missing'}); use a new table"
        )
    other = {r.get("digest") for r in rows} - {spec.digest}
    if other:
        raise BessHilError(
            f"-o {shown(path)}: written by another campaign or an earlier version of {spec.source} "
            f"(digest {sorted(map(str, other))[0]}, now {spec.digest}); use a new table"
        )
    index = {t.key: t.index for t in tasks}
    for n, r in enumerate(rows, start=1):
        if index.get(r["key"]) != r["point"]:
            what = (
                f"its key is point {index[r['key']]}'s, not point {r['point']}'s"
                if r["key"] in index
                else f"its key {str(r['key'])[:60]!r} is not a point of this campaign"
            )
            raise BessHilError(
                f"-o {shown(path)}: row {n} (point {r['point']}): {what} (a damaged or edited "
                "table?); use a new table"
            )
    return [r for r in rows if not str(r.get("verdict", "")).startswith("error")]


def run_campaign(
    spec: CampaignSpec,
    table: str | Path,
    *,
    points: int | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    progress=None,
    tasks: list[Task] | None = None,
) -> CampaignResult:
    """Run the points of ``spec`` (the first ``points``) not yet in ``table``.

    ``progress``: a :class:`bus_sim.progress.CountProgress` (or None); ``tasks``: the points
    already built by :func:`build_points`.
    """
    path = Path(table)
    check_suffix(path)
    if points is not None and points < 1:
        raise BessHilError(f"--points {points}: must be at least 1")
    every = build_points(spec) if tasks is None else tasks
    tasks = every if points is None else every[:points]
    cols = table_columns(spec.params, list(spec.metrics))
    rows = _existing(spec, path, cols, every)
    done = {r["key"] for r in rows}
    todo = [t for t in tasks if t.key not in done]
    skipped = len(tasks) - len(todo)
    started = time.perf_counter()
    ran = failed = 0
    last_write = 0.0
    interrupted = False
    if progress is not None:
        progress.total = len(tasks)
        progress.update(skipped, force=True)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        check_output_path(str(path), "-o")  # names a file where a directory should be
        raise LogFileError(
            f"-o {shown(path)}: cannot make its directory: {exc.strerror or exc}"
        ) from None
    check_writable(path)  # before any point runs: a table that cannot be written is found now
    every_s = WRITE_EVERY_S
    results = execute(todo, workers=workers, scheduler=scheduler)
    try:
        for task, result in results:
            rows.append({**_base_row(spec, task), **result})
            ran += 1
            failed += str(result.get("verdict", "")).startswith("error")
            if progress is not None:
                progress.update(skipped + ran, failed)
            now = time.perf_counter()
            if now - last_write >= every_s:
                write_table(path, cols, sorted(rows, key=lambda r: r["point"]))
                last_write = time.perf_counter()
                # a large table: rewrite it for at most a tenth of the time
                every_s = max(WRITE_EVERY_S, 10 * (last_write - now))
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        close = getattr(results, "close", None)
        if close is not None:
            close()
        write_table(path, cols, sorted(rows, key=lambda r: r["point"]))
        if progress is not None:
            progress.close(skipped + ran, failed)
    return CampaignResult(
        total=len(tasks),
        skipped=skipped,
        ran=ran,
        failed=failed,
        wall_s=time.perf_counter() - started,
        table=path,
        interrupted=interrupted,
    )
