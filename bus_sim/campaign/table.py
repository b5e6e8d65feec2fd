"""A campaign's results table on disk: Parquet (pyarrow) or CSV, chosen by the suffix.

One row per point (columns: :mod:`bus_sim.campaign.columns`). The file is rewritten whole
after completed points, as ``<stem>.partial<suffix>`` next to it (flushed to disk) and renamed
over it (:func:`bus_sim.outpath.atomic_output`): a crash or a failed write never leaves a
truncated table under its name, and the partial file is removed. CSV cells: floats as ``repr``
(exact), booleans ``True``/``False``, an empty cell for "not computed"; read back typed.

Reading checks the table before anything uses it (``bess-hil report TABLE``, a resumed
``sweep``): a regular file of at most ``LIMITS["campaign table"]`` bytes
(dbc/textfile.py), every row with a cell per column, the fixed columns present and
of their types (``point`` a distinct integer >= 0, ``key`` a distinct text, ``verdict`` a text,
metrics numbers or booleans), every cell a plain value; a damaged table is one line naming
the row and the column.
"""

from __future__ import annotations

import contextlib
import csv
import io
import os
import re
from pathlib import Path
from typing import Any

from bus_sim.campaign.columns import AFTER_PARAMS, HEAD, METRICS, TAIL
from bus_sim.outpath import atomic_output, check_output_path, partial_path
from dbc import textfile
from dbc.errors import BessHilError, LogFileError

SUFFIXES = (".parquet", ".csv")
_INT = re.compile(r"^-?\d+$")


def check_suffix(path: str | Path) -> str:
    suffix = Path(path).suffix.lower()
    if suffix not in SUFFIXES:
        raise BessHilError(f"-o {path}: a campaign table is .parquet or .csv")
    if suffix == ".parquet":
        from bus_sim.optional import require

        require("pyarrow", "bess-hil[campaign]", "a Parquet campaign table")
    return suffix


def _cell(text: str) -> Any:
    if text == "":
        return None
    if text in ("True", "False"):
        return text == "True"
    if _INT.match(text):
        return int(text)
    try:
        return float(text)
    except ValueError:
        return text


def _text(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return str(value)


class TableError(BessHilError, ValueError):
    """A campaign table that cannot be used: unreadable, damaged, not a campaign table."""


#: Fixed columns and the kinds of values they hold (None: not computed, always allowed).
_INTEGER_COLUMNS = ("point", "replicate", "seed")
_TEXT_COLUMNS = ("key", "verdict")
_NUMBER_COLUMNS = ("wall_s",)
_SCALARS = (bool, int, float, str)


def _damaged(path: Path, where: str, reason: str) -> TableError:
    return TableError(f"{textfile.shown(path)}: damaged campaign table: {where}: {reason}")


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def check_rows(path: Path, columns: list[str], rows: list[dict[str, Any]]) -> None:
    """Raise one-line :class:`TableError` unless ``columns``/``rows`` are a campaign table's."""
    if len(set(columns)) != len(columns):
        twice = sorted({c for c in columns if columns.count(c) > 1})
        raise _damaged(path, "header", f"column {twice[0]!r} appears twice")
    missing = [c for c in (*HEAD, *AFTER_PARAMS, *TAIL) if c not in columns]
    if missing:
        raise TableError(
            f"{textfile.shown(path)}: not a campaign table of bess-hil sweep "
            f"(no column {', '.join(repr(c) for c in missing[:3])}"
            f"{' ...' if len(missing) > 3 else ''})"
        )
    points: dict[int, int] = {}
    keys: dict[str, int] = {}
    for n, row in enumerate(rows, start=1):
        where = f"row {n}"
        for col in columns:
            v = row.get(col)
            if v is not None and not isinstance(v, _SCALARS):
                raise _damaged(
                    path,
                    f"{where}, column {col!r}",
                    f"{type(v).__name__} {_show(v)} is not a plain value",
                )
            if v is None:
                continue
            if col in _INTEGER_COLUMNS and (isinstance(v, bool) or not isinstance(v, int) or v < 0):
                raise _damaged(
                    path, f"{where}, column {col!r}", f"{_show(v)} is not an integer >= 0"
                )
            if isinstance(v, str) and "\x00" in v:
                raise _damaged(path, f"{where}, column {col!r}", "a NUL character")
            if col in _TEXT_COLUMNS and not isinstance(v, str):
                raise _damaged(path, f"{where}, column {col!r}", f"{_show(v)} is not a text")
            if (col in _NUMBER_COLUMNS or col in METRICS) and isinstance(v, str):
                raise _damaged(path, f"{where}, column {col!r}", f"{_show(v)} is not a number")
        for col in ("point", "key", "verdict"):
            if row.get(col) is None:
                raise _damaged(path, f"{where}, column {col!r}", "empty")
        point, key = row["point"], row["key"]
        if point in points:
            raise _damaged(path, where, f"point {point} is also row {points[point]}")
        if key in keys:
            raise _damaged(path, where, f"its key is also row {keys[key]}'s")
        points[point], keys[key] = n, n


def _read_csv(path: Path, fh) -> tuple[list[str], list[dict[str, Any]]]:
    text = io.TextIOWrapper(fh, encoding="utf-8-sig", newline="")
    reader = csv.reader(text, strict=True)
    header = next(reader, None)
    if header is None:
        raise TableError(f"{textfile.shown(path)}: empty file, not a campaign table")
    rows = []
    for n, cells in enumerate(reader, start=1):
        if len(cells) != len(header):
            raise _damaged(
                path, f"row {n} (line {reader.line_num})",
                f"{len(cells)} cells, the header has {len(header)} (a truncated or edited table?)",
            )  # fmt: skip
        rows.append({c: _cell(v) for c, v in zip(header, cells)})
    return header, rows


#: How much larger than the file limit a Parquet table may be decoded: a small file of
#: repeated values (a "Parquet bomb") would otherwise expand to more than the memory. Read in
#: batches of :data:`PARQUET_BATCH` rows, so at most one batch is decoded beyond the limit.
PARQUET_EXPANSION = 4
PARQUET_BATCH = 256


def _read_parquet(path: Path, parquet) -> tuple[list[str], list[dict[str, Any]]]:
    most = PARQUET_EXPANSION * textfile.LIMITS["campaign table"]
    columns = list(parquet.schema_arrow.names)
    rows: list[dict[str, Any]] = []
    size = 0
    for batch in parquet.iter_batches(batch_size=PARQUET_BATCH):
        size += batch.nbytes
        if size > most:
            raise TableError(
                f"{textfile.shown(path)}: its {parquet.metadata.num_rows:,} rows are more than "
                f"{textfile.limit_text(most)} decoded, more than a campaign table may be"
            )
        rows += batch.to_pylist()
    return columns, rows


def read_table(path: str | Path) -> tuple[list[str], list[dict[str, Any]]]:
    """(columns, rows) of a campaign table, checked (:func:`check_rows`)."""
    path = Path(path)
    suffix = check_suffix(path)
    try:
        with textfile.open_regular(path, "campaign table") as fh:
            if suffix == ".csv":
                columns, rows = _read_csv(path, fh)
            else:
                import pyarrow.parquet as pq

                columns, rows = _read_parquet(path, pq.ParquetFile(fh))
    except textfile.InputFileError as exc:
        raise TableError(str(exc)) from None
    except BessHilError:
        raise
    except Exception as exc:  # noqa: BLE001 - pyarrow and csv raise their own kinds
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise TableError(
            f"{textfile.shown(path)}: cannot read the campaign table: {reason}"
        ) from exc
    check_rows(path, columns, rows)
    return columns, rows


def check_writable(path: str | Path) -> None:
    """Raise one-line :class:`LogFileError` unless the table's partial file can be made next to
    ``path`` (the directory is there and writable, ``path`` is no directory); leaves nothing."""
    path = str(path)
    check_output_path(path, "-o")
    tmp = partial_path(path)
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return  # a stale partial file (or link): atomic_output replaces it
    except OSError as exc:
        raise LogFileError(
            f"-o {textfile.shown(path)}: cannot write: {exc.strerror or exc}"
        ) from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.remove(tmp)


def write_table(path: str | Path, columns: list[str], rows: list[dict[str, Any]]) -> None:
    """Write ``rows`` (missing cells empty) atomically: to the partial file, flushed to disk,
    then renamed over ``path``; on any failure the partial file is removed and ``path`` left
    as it was (an ``OSError`` is one line naming ``-o path``)."""
    path = Path(path)
    suffix = check_suffix(path)
    with atomic_output(str(path), "-o") as tmp:
        with open(tmp, "wb") as fh:
            if suffix == ".csv":
                text = io.TextIOWrapper(fh, encoding="utf-8", newline="")
                writer = csv.writer(text)
                writer.writerow(columns)
                for row in rows:
                    writer.writerow([_text(row.get(c)) for c in columns])
                text.flush()
                text.detach()
            else:
                import pyarrow.parquet as pq

                pq.write_table(_arrow_table(columns, rows), fh)
            fh.flush()
            os.fsync(fh.fileno())
    _sync_dir(path.parent)


def _arrow_table(columns: list[str], rows: list[dict[str, Any]]):
    """The rows as a pyarrow table, a column per field; a column whose values Arrow cannot
    hold in one type (``"auto"`` and numbers for ``estimator.rho0``, an integer beyond int64)
    is stored as their CSV texts."""
    import pyarrow as pa

    arrays = []
    for c in columns:
        values = [row.get(c) for row in rows]
        try:
            arrays.append(pa.array(values))
        except (pa.ArrowInvalid, pa.ArrowTypeError, OverflowError):
            arrays.append(pa.array([None if v is None else _text(v) for v in values], pa.string()))
    return pa.table(arrays, names=columns)


def _sync_dir(directory: Path) -> None:
    """Make the rename durable (where the file system lets a directory be synced)."""
    with contextlib.suppress(OSError):
        fd = os.open(directory or ".", os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
