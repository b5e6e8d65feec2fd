"""Shipped scenarios cut to another duration, written where a test wants them (tests import
this module: pytest puts tests/ on the path)."""

from __future__ import annotations

import re
from pathlib import Path

from hil_scenarios import shipped


def shortened(name: str, directory: Path, hours: float, stem: str | None = None) -> Path:
    """A copy of shipped scenario ``name`` with ``duration_h = hours``, in ``directory`` as
    ``<stem>.toml`` (default ``<name>_<hours>h``)."""
    text = shipped(name).read_text(encoding="utf-8")
    new, count = re.subn(r"(?m)^duration_h = [0-9.]+", f"duration_h = {hours!r}", text)
    assert count == 1, f"{name}: no single duration_h line"
    path = Path(directory) / f"{stem or f'{name}_{hours:g}h'}.toml"
    path.write_text(new, encoding="utf-8")
    return path
