"""Scenario files (TOML) of bess-hil, their schema and their validation."""

from __future__ import annotations

from pathlib import Path

SCENARIO_DIR: Path = Path(__file__).parent


def shipped(name: str) -> Path:
    """Path of a shipped scenario, e.g. ``shipped("case1")``."""
    return SCENARIO_DIR / f"{name}.toml"
