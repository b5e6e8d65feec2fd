"""Bounded reading of the input files bess-hil reads (docs/bad_input.md, "Files").

Every input file (a scenario, the load CSV files it names, the DBC, a campaign file and its
table) is read through :func:`read_bytes` / :func:`read_text` / :func:`open_regular`:

- only a regular file (after following symbolic links) is read: a FIFO, a device, a socket or
  a directory is refused in one line (``x.toml: not a regular file (a FIFO)``) before it is
  opened for reading data, so ``/dev/zero`` never fills the memory and a FIFO never blocks;
- each kind of file has a size limit (:data:`LIMITS`); a larger file is refused from its size,
  and at most limit + 1 bytes are read (a file that grows while it is read is refused too);
- text is UTF-8 (a DBC: cp1252, as cantools reads it); a UTF-8 byte-order mark is skipped, a
  UTF-16/UTF-32 one is refused by name.

:func:`loads_toml` parses TOML with a nesting limit (:data:`MAX_TOML_DEPTH`): a document nested
deeper (``a = [[[[...]]]]``) is refused in one line instead of a ``RecursionError``.

Problems raise :class:`InputFileError` (one line, exit code 2); the loaders turn it into their
own error kinds. :func:`shown` is a path as it appears in a message: control characters (a
newline in a file name) escaped, so a message stays one line.
"""

from __future__ import annotations

import contextlib
import os
import stat
import sys
from collections.abc import Iterator
from typing import IO, Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - python 3.10
    import tomli as tomllib

from dbc.errors import BessHilError

KiB = 1 << 10
MiB = 1 << 20

#: The largest file of each kind read, bytes. The shipped files are far smaller: scenarios
#: under 4 KiB, the DBC 0.6 MiB (the SecOC FD one 0.9 MiB), campaign files under 2 KiB, a
#: campaign table of 100,000 points (the most a campaign may have) about 70 MB.
LIMITS: dict[str, int] = {
    "scenario": 1 * MiB,
    "load CSV": 64 * MiB,
    "DBC": 16 * MiB,
    "campaign": 1 * MiB,
    "campaign table": 256 * MiB,
}
#: The deepest nesting of arrays and tables a TOML file may have (the scenario format needs 5:
#: ``nodes[i].load.points[j]``).
MAX_TOML_DEPTH = 32

_BOM_UTF8 = b"\xef\xbb\xbf"
#: Byte-order marks of encodings we do not read (longest first: UTF-32 LE starts as UTF-16 LE).
_OTHER_BOMS = (
    (b"\xff\xfe\x00\x00", "UTF-32"),
    (b"\x00\x00\xfe\xff", "UTF-32"),
    (b"\xff\xfe", "UTF-16"),
    (b"\xfe\xff", "UTF-16"),
)
_KINDS_OF_FILE = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


class InputFileError(BessHilError, OSError):
    """An input file that is not read: missing, not a regular file, too large, not text.

    ``path`` is the file as shown (:func:`shown`), ``reason`` the problem without it.
    """

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        self.path = shown(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


class TomlDepthError(ValueError):
    """A TOML document nested deeper than :data:`MAX_TOML_DEPTH`; ``field`` is where."""

    def __init__(self, field: str, reason: str) -> None:
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}")

    def __reduce__(self):
        return (type(self), (self.field, self.reason))


def shown(path: str | os.PathLike[str]) -> str:
    """``path`` as one line of a message: non-printable characters escaped (``a\\nb.toml``)."""
    text = os.fspath(path)
    if isinstance(text, bytes):  # pragma: no cover - we take str paths
        text = os.fsdecode(text)
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def limit_text(limit: int) -> str:
    """``1 MiB``, ``64 MiB``, ``512 KiB``, ``100 bytes``."""
    for unit, size in (("GiB", 1 << 30), ("MiB", MiB), ("KiB", KiB)):
        if limit >= size and limit % size == 0:
            return f"{limit // size} {unit}"
    return f"{limit:,} bytes"


def _what(mode: int) -> str | None:
    """``None`` for a regular file, else what it is (``a FIFO``)."""
    if stat.S_ISREG(mode):
        return None
    for test, name in _KINDS_OF_FILE:
        if test(mode):
            return name
    return "not a file"  # pragma: no cover - a whiteout, a door ...


def printable(text: str, limit: int = 200) -> str:
    """``text`` for a message: whitespace runs as one space, other non-printable characters
    escaped (a garbled file's bytes in a parser's message), at most ``limit`` characters."""
    text = shown(" ".join(text.split()))
    return text if len(text) <= limit else text[: limit - 3] + "..."


def not_regular(path: str | os.PathLike[str]) -> str | None:
    """Why ``path`` is not read (``not a regular file (a FIFO)``, ``no such file``), or None."""
    try:
        what = _what(os.stat(os.fspath(path)).st_mode)
    except OSError as exc:
        return _refuse_os(os.fspath(path), exc).reason
    return None if what is None else f"not a regular file ({what})"


def _refuse_os(path: str, exc: OSError) -> InputFileError:
    if isinstance(exc, FileNotFoundError):
        return InputFileError(path, "no such file")
    return InputFileError(path, f"cannot read: {exc.strerror or exc}")


@contextlib.contextmanager
def open_regular(path: str | os.PathLike[str], kind: str) -> Iterator[IO[bytes]]:
    """The regular file ``path`` open for binary reading, checked to be at most
    ``LIMITS[kind]`` bytes: for readers that stream (CSV, Parquet). Refuses anything
    that is not a regular file before opening it, and checks the opened file again (it may
    have been replaced between the two)."""
    name = os.fspath(path)
    limit = LIMITS[kind]
    try:
        what = _what(os.stat(name).st_mode)
    except OSError as exc:
        raise _refuse_os(name, exc) from exc
    if what is not None:
        raise InputFileError(name, f"not a regular file ({what})")
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(name, flags | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise _refuse_os(name, exc) from exc
    try:
        st = os.fstat(fd)
        what = _what(st.st_mode)
        if what is not None:
            raise InputFileError(name, f"not a regular file ({what})")
        if st.st_size > limit:
            raise InputFileError(name, _too_large(st.st_size, kind))
        fh = os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
    with fh:
        yield fh


def _too_large(size: int, kind: str) -> str:
    return (
        f"{size:,} bytes is more than a {kind} file may have "
        f"({limit_text(LIMITS[kind])}, docs/bad_input.md)"
    )


def read_bytes(path: str | os.PathLike[str], kind: str) -> bytes:
    """The contents of regular file ``path``, at most ``LIMITS[kind]`` bytes (else refused)."""
    limit = LIMITS[kind]
    with open_regular(path, kind) as fh:
        try:
            data = fh.read(limit + 1)
        except OSError as exc:
            raise _refuse_os(os.fspath(path), exc) from exc
    if len(data) > limit:  # it grew after the size was checked
        raise InputFileError(
            path, f"more than {limit_text(limit)}, the most a {kind} file may have"
        )
    return data


def decode(
    data: bytes, path: str | os.PathLike[str], encoding: str = "utf-8", errors: str = "strict"
) -> str:
    """``data`` as text: a UTF-8 byte-order mark skipped (the rest then read as UTF-8), a
    UTF-16/32 one refused by name, an undecodable byte refused with its offset (``errors``:
    as :meth:`bytes.decode`; ``"replace"`` never refuses a byte)."""
    if data.startswith(_BOM_UTF8):
        data, encoding = data[len(_BOM_UTF8) :], "utf-8"
    else:
        for bom, name in _OTHER_BOMS:
            if data.startswith(bom):
                raise InputFileError(path, f"{name} text (byte-order mark); save it as UTF-8")
    try:
        return data.decode(encoding, errors)
    except UnicodeDecodeError as exc:
        label = "UTF-8" if encoding.replace("-", "").lower() == "utf8" else encoding
        raise InputFileError(path, f"not {label} text (byte {exc.start})") from None


def read_text(path: str | os.PathLike[str], kind: str, encoding: str = "utf-8") -> str:
    """:func:`read_bytes` then :func:`decode`."""
    return decode(read_bytes(path, kind), path, encoding)


# ---- TOML ----------------------------------------------------------------------------------


def _step(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    part = key if key.replace("_", "").replace("-", "").isalnum() else f'"{key}"'
    return f"{path}.{part}" if path else part


def too_deep(doc: Any, limit: int = MAX_TOML_DEPTH) -> str | None:
    """The field path of the first array or table of ``doc`` nested more than ``limit`` deep
    (the document itself is depth 0), or ``None``. Iterative: any depth is fine."""
    stack: list[tuple[Any, int, str]] = [(doc, 0, "")]
    while stack:
        value, depth, path = stack.pop()
        if isinstance(value, dict):
            items: Any = value.items()
        elif isinstance(value, list):
            items = enumerate(value)
        else:
            continue
        if depth > limit:
            return path
        for key, child in items:
            if isinstance(child, (dict, list)):
                stack.append((child, depth + 1, _step(path, key)))
    return None


def _depth_reason(limit: int) -> str:
    return f"arrays and tables nested more than {limit} deep"


def loads_toml(text: str, limit: int = MAX_TOML_DEPTH) -> dict[str, Any]:
    """``tomllib.loads(text)``, refusing a document nested more than ``limit`` deep.

    Raises ``tomllib.TOMLDecodeError`` for a syntax error and :class:`TomlDepthError` (naming
    the field where the nesting goes too deep, or ``toml`` when the parser's recursion gave
    out first) for nesting.
    """
    try:
        doc = tomllib.loads(text)
    except RecursionError:
        raise TomlDepthError("toml", _depth_reason(limit)) from None
    where = too_deep(doc, limit)
    if where is not None:
        if len(where) > 60:  # the first steps of the path
            cut = max(where.rfind("[", 0, 60), where.rfind(".", 0, 60))
            where = where[: cut if cut > 0 else 60] + "..."
        raise TomlDepthError(where or "toml", _depth_reason(limit))
    return doc


__all__ = [
    "LIMITS",
    "MAX_TOML_DEPTH",
    "InputFileError",
    "TomlDepthError",
    "decode",
    "limit_text",
    "loads_toml",
    "not_regular",
    "open_regular",
    "printable",
    "read_bytes",
    "read_text",
    "shown",
    "too_deep",
]
