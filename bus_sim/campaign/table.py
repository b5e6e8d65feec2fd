"""A campaign's results table on disk: Parquet (pyarrow) or CSV, chosen by the suffix.

One row per point (columns: :mod:`bus_sim.campaign.columns`). The file is rewritten whole,
through a temporary file and a rename, after completed points, so an interrupted campaign
leaves a complete table of the points done so far. CSV cells: floats as ``repr`` (exact),
booleans ``True``/``False``, an empty cell for "not computed"; read back typed.
"""

from __future__ import annotations

import csv
import os
import re
from pathlib import Path
from typing import Any

from bms_node.errors import BessHilError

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


def read_table(path: str | Path) -> tuple[list[str], list[dict[str, Any]]]:
    """(columns, rows) of a campaign table."""
    path = Path(path)
    try:
        if check_suffix(path) == ".csv":
            with path.open(newline="", encoding="utf-8") as fh:
                reader = csv.DictReader(fh)
                rows = [{k: _cell(v) for k, v in row.items()} for row in reader]
                return list(reader.fieldnames or []), rows
        import pyarrow.parquet as pq

        table = pq.read_table(path)
        return list(table.column_names), table.to_pylist()
    except BessHilError:
        raise
    except FileNotFoundError:
        raise BessHilError(f"{path}: no such file") from None
    except Exception as exc:  # noqa: BLE001 - pyarrow and csv raise their own kinds
        raise BessHilError(f"{path}: cannot read the campaign table: {exc}") from exc


def write_table(path: str | Path, columns: list[str], rows: list[dict[str, Any]]) -> None:
    """Write ``rows`` (missing cells empty) atomically."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        if check_suffix(path) == ".csv":
            with tmp.open("w", newline="", encoding="utf-8") as fh:
                writer = csv.writer(fh)
                writer.writerow(columns)
                for row in rows:
                    writer.writerow([_text(row.get(c)) for c in columns])
        else:
            import pyarrow as pa
            import pyarrow.parquet as pq

            data = {c: [row.get(c) for row in rows] for c in columns}
            pq.write_table(pa.table(data), tmp)
        os.replace(tmp, path)
    except OSError as exc:
        raise BessHilError(f"-o {path}: cannot write the campaign table: {exc}") from exc
