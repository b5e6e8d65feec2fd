"""The key model and where keys come from: a key file, or simulation keys from a seed.

Key model (symmetric MACs: whoever can check a sender's frames can also forge them):

- ``sync``: one network key for the bus master's broadcasts (Sync, NMT); every node holds it.
- ``link.<n>``: a per-link key between node n and the simulator, for Meas_n, Cmd_n and (CAN FD)
  Diag_n: only those two parties hold it, so no other node can forge a node's set-point or its
  measurements.
- ``est.<n>``: a per-sender key for node n's Est broadcast, held by n and its neighbours.

The simulator (bus master, plant and logger) holds every key. Limitations, stated: a
compromised node holds ``sync`` and can forge Sync and NMT frames for every node, and holds
``est.j`` of each neighbour j, so it can impersonate j towards j's other neighbours (one
insider can appear as several liars, which the W-MSR bound with F = 1 does not cover). Per-link
Est keys need one MAC per receiver in each Est frame (room only in CAN FD); not built.

Key file (``--key-file PATH``): UTF-8 text (a leading byte order mark is skipped), one key
per line, ``<name> <32 hex digits>`` (AES-128), ``#`` starts a comment; the file must not be
readable by group or other (``chmod 600``). A key ID (what the log records; never the key) is ``<name>:<6 hex digits>``,
the key's check value: the first 3 bytes of the CMAC of 16 zero bytes.

Simulation keys (no key file, in-process runs only): key ``name`` = the first 16 bytes of
AES-CMAC(seed key, "bess-hil simulation key " + name), seed key = SHA-256 of the seed's
decimal text, first 16 bytes. The log records the seed, marked simulation-only.
"""

from __future__ import annotations

import codecs
import hashlib
import os
import stat
from collections.abc import Iterable, Mapping
from pathlib import Path

from dbc.errors import KeyFileError
from dbc.secoc.cmac import KEY_BYTES, Authenticator
from dbc.secoc.freshness import fingerprint

SYNC_KEY = "sync"


def est_key(node_id: int) -> str:
    return f"est.{node_id}"


def link_key(node_id: int) -> str:
    return f"link.{node_id}"


def node_keys(node_id: int, neighbours: Iterable[int]) -> list[str]:
    """The keys node ``node_id`` holds."""
    return [SYNC_KEY, link_key(node_id), est_key(node_id), *(est_key(j) for j in neighbours)]


def all_keys(node_ids: Iterable[int]) -> list[str]:
    """Every key of a run (what the simulator holds)."""
    ids = sorted(node_ids)
    return [SYNC_KEY, *(link_key(n) for n in ids), *(est_key(n) for n in ids)]


def key_id(name: str, key: bytes) -> str:
    """The key's ID: name and check value (first 3 bytes of CMAC(key, 16 zero bytes))."""
    return f"{name}:{Authenticator(key).mac(bytes(16))[:3].hex()}"


class KeyRing:
    """Named AES-128 keys and their authenticators; ``source`` says where they came from."""

    def __init__(self, keys: Mapping[str, bytes], source: str, seed: int | None = None) -> None:
        self.source = source  # "file:<path>" or "simulation"
        self.seed = seed
        self._keys = dict(keys)
        self._auth = {name: Authenticator(k) for name, k in self._keys.items()}

    def __contains__(self, name: str) -> bool:
        return name in self._auth

    def auth(self, name: str) -> Authenticator:
        return self._auth[name]

    def subset(self, names: Iterable[str], who: str) -> KeyRing:
        """The keys ``names`` only (a node's share); a missing one is a one-line error."""
        wanted = list(names)
        for name in wanted:
            if name not in self._keys:
                raise KeyFileError(f"{self.source}: no key {name!r} (needed by {who})")
        return KeyRing({n: self._keys[n] for n in wanted}, self.source, self.seed)

    def fingerprints(self) -> list[str]:
        """The keys' fingerprints (:func:`dbc.secoc.freshness.fingerprint`: they name the
        keys' epoch state; never the keys)."""
        return sorted({fingerprint(k) for k in self._keys.values()})

    def ids(self) -> dict[str, str]:
        """name -> key ID, for the log (never the keys)."""
        return {name: key_id(name, k) for name, k in sorted(self._keys.items())}

    def record(self) -> dict:
        """What a log records of the keys: their source, IDs and (simulation only) the seed."""
        out: dict = {"source": "file" if self.source.startswith("file:") else self.source}
        if self.seed is not None:
            out["seed"] = self.seed
            out["note"] = "simulation-only keys derived from the seed; not for use on a real bus"
        out["key_ids"] = self.ids()
        return out


def simulation_keys(seed: int, names: Iterable[str]) -> KeyRing:
    """Simulation keys for ``names`` from ``seed`` (see the module docstring)."""
    root = Authenticator(hashlib.sha256(str(int(seed)).encode()).digest()[:KEY_BYTES])
    keys = {n: root.mac(f"bess-hil simulation key {n}".encode()) for n in names}
    return KeyRing(keys, "simulation", seed=int(seed))


def load_key_file(path: str | Path) -> KeyRing:
    """Read a key file (see the module docstring); :class:`KeyFileError` in one line."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
    except FileNotFoundError as exc:
        raise KeyFileError(f"{path}: no such key file") from exc
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read key file: {exc.strerror}") from exc
    if not stat.S_ISREG(mode):
        raise KeyFileError(f"{path}: key file is not a regular file")
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise KeyFileError(
            f"{path}: mode {stat.S_IMODE(mode):04o} lets group or other read the keys; "
            f"chmod 600 {path}"
        )
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read key file: {exc.strerror}") from exc
    text = _text(path, raw)
    keys: dict[str, bytes] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        body = line.split("#", 1)[0].strip()
        if not body:
            continue
        parts = body.split()
        where = f"{path}:{lineno}"
        if len(parts) != 2:
            raise KeyFileError(f"{where}: expected '<name> <32 hex digits>'")
        name, hexkey = parts
        if not (name.isascii() and name.isprintable()):
            raise KeyFileError(f"{where}: key name {name!r} has a character that is not ASCII")
        try:
            key = bytes.fromhex(hexkey)
        except ValueError as exc:
            raise KeyFileError(f"{where}: key {name!r} is not hex digits") from exc
        if len(key) != KEY_BYTES:
            raise KeyFileError(
                f"{where}: key {name!r} is {len(key)} bytes; AES-128 keys are {KEY_BYTES} "
                f"bytes ({2 * KEY_BYTES} hex digits)"
            )
        if name in keys:
            raise KeyFileError(f"{where}: key {name!r} given twice")
        keys[name] = key
    return KeyRing(keys, f"file:{path}")


#: Byte order marks of encodings a key file must not be in (UTF-32 first: it starts like UTF-16).
_OTHER_BOMS = (
    (codecs.BOM_UTF32_LE, "UTF-32"), (codecs.BOM_UTF32_BE, "UTF-32"),
    (codecs.BOM_UTF16_LE, "UTF-16"), (codecs.BOM_UTF16_BE, "UTF-16"),
)  # fmt: skip


def _text(path: Path, raw: bytes) -> str:
    """The key file's text: UTF-8, with or without a byte order mark (some editors write one;
    it is skipped); a UTF-16 or UTF-32 file, or bytes that are not UTF-8, in one line."""
    if raw.startswith(codecs.BOM_UTF8):
        raw = raw[len(codecs.BOM_UTF8) :]
    else:
        for bom, name in _OTHER_BOMS:
            if raw.startswith(bom):
                raise KeyFileError(
                    f"{path}: key file is {name} (it starts with a {name} byte order mark); "
                    "save it as UTF-8"
                )
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise KeyFileError(
            f"{path}:{line}: not UTF-8 (byte 0x{raw[exc.start]:02x}); key files are UTF-8 text"
        ) from None


def write_key_file(path: str | Path, names: Iterable[str]) -> Path:
    """A new key file with random keys for ``names`` (mode 0600)."""
    path = Path(path)
    lines = ["# bess-hil SecOC keys: <name> <32 hex digits>; keep this file private"]
    lines += [f"{n} {os.urandom(KEY_BYTES).hex()}" for n in names]
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write("\n".join(lines) + "\n")
    return path
