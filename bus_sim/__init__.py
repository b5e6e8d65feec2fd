"""bess-hil bus simulator: plant, clock, runners, MCAP logging and the ``bess-hil`` command line."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version(
        "bess-hil"
    )  # the one source: pyproject.toml, through the installed metadata
except PackageNotFoundError:  # pragma: no cover - run from a tree that was never installed
    __version__ = "0+unknown"
