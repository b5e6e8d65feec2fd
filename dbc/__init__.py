"""The DBC file of bess-hil: the one definition of every frame on the bus."""

from __future__ import annotations

from pathlib import Path

DBC_PATH: Path = Path(__file__).with_name("bess_hil.dbc")


def dbc_path() -> Path:
    """Return the path of the installed ``bess_hil.dbc``."""
    return DBC_PATH
