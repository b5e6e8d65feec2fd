"""Optional packages: when one is missing, one line says what it is for and what to install.

matplotlib (``bess-hil report``) is a dependency of bess-hil; the check stays for an
installation made without it (``pip install --no-deps``). Log formats python-can reads and
writes only with an extra package are in :data:`FORMAT_PACKAGES` (today ``.mf4``: asammdf).
"""

from __future__ import annotations

import importlib
import os

from dbc.errors import BessHilError

#: Log suffix -> (module python-can imports for it, what ``pip install`` takes).
FORMAT_PACKAGES = {".mf4": ("asammdf", "asammdf")}


class MissingPackageError(BessHilError):
    """An optional package a command needs is not installed (exit 2, one line)."""


def require(module: str, pip_name: str, what: str) -> None:
    """Import ``module`` or raise :class:`MissingPackageError` naming ``what`` needs it."""
    try:
        importlib.import_module(module)
    except ImportError as exc:
        raise MissingPackageError(
            f"{what} needs the {module} package, which is not installed: pip install {pip_name}"
        ) from exc


def require_for_log(path: str | os.PathLike[str], action: str) -> None:
    """The package of ``path``'s format, if it needs one (``action``: "read" or "write")."""
    name = os.fspath(path)
    suffix = os.path.splitext(name)[1].lower()
    if suffix in FORMAT_PACKAGES:
        module, pip_name = FORMAT_PACKAGES[suffix]
        require(module, pip_name, f"{name}: to {action} {suffix} files, python-can")
