"""Run a campaign into its table, resuming: :func:`run_campaign`.

The points already in the table (same campaign digest, a verdict that is not an error) are not
run again; the others go to the executor, and every completed point is added to the table,
which is rewritten at most once a second and at the end (also on an interrupt), sorted by
point. A table written by another campaign, or by this one before its file or its base
scenario changed, is refused in one line.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bms_node.errors import BessHilError
from bus_sim.campaign.columns import columns as table_columns
from bus_sim.campaign.executors import execute
from bus_sim.campaign.points import Task, build_points
from bus_sim.campaign.spec import CampaignSpec
from bus_sim.campaign.table import check_suffix, read_table, write_table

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


def _existing(spec: CampaignSpec, path: Path, cols: list[str]) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    have, rows = read_table(path)
    if have != cols:
        raise BessHilError(
            f"-o {path}: the table's columns are not this campaign's "
            f"({', '.join(c for c in have if c not in cols) or 'some missing'}); use a new table"
        )
    other = {r.get("digest") for r in rows} - {spec.digest}
    if other:
        raise BessHilError(
            f"-o {path}: written by another campaign or an earlier version of {spec.source} "
            f"(digest {sorted(map(str, other))[0]}, now {spec.digest}); use a new table"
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
    tasks = build_points(spec) if tasks is None else tasks
    if points is not None:
        tasks = tasks[:points]
    cols = table_columns(spec.params, list(spec.metrics))
    rows = _existing(spec, path, cols)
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
    path.parent.mkdir(parents=True, exist_ok=True)
    results = execute(todo, workers=workers, scheduler=scheduler)
    try:
        for task, result in results:
            rows.append({**_base_row(spec, task), **result})
            ran += 1
            failed += str(result.get("verdict", "")).startswith("error")
            if progress is not None:
                progress.update(skipped + ran, failed)
            now = time.perf_counter()
            if now - last_write >= WRITE_EVERY_S:
                write_table(path, cols, sorted(rows, key=lambda r: r["point"]))
                last_write = now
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
