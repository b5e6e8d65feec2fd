"""Freshness values: (epoch, tick, seq), never repeated within a run, per data ID.

- *tick*: the Sync tick a frame belongs to (the simulator's tick counter; a node takes it from
  the last Sync it authenticated). Est(k), Cmd(k) and Meas(k) all carry tick k: one frame per
  data ID per tick. *seq*: frames of one data ID within a tick (NMT commands; 0 otherwise).
- *epoch*: the simulator's start counter (a SecOC "trip counter"). It belongs to the keys, not
  to the key file's path: a run with a key file takes :func:`next_epoch` of its keys (one
  :class:`EpochStore` per key, named by the key's :func:`fingerprint`, in :func:`state_dir`),
  incremented before the first Sync, so a copy of the key file, a link to it or the same keys
  in another file continue the epoch; a run with simulation keys uses :data:`SIMULATION_EPOCH`
  (recorded in the log; lockstep logs stay reproducible). A new epoch makes every earlier frame
  stale: a restarted simulator opens no replay window.

A frame carries only the low ``bits`` bits of its tick; :func:`rebuild` gives the full tick
nearest below the receiver's reference (its last authenticated Sync tick, plus one: a Meas
of tick k arrives just before Sync k).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import stat
from collections.abc import Iterable
from pathlib import Path

from dbc.errors import KeyFileError

#: The epoch of a run with simulation keys (an earlier run is modelled as epoch 0).
SIMULATION_EPOCH = 1
#: Environment variable naming the state directory (default: :func:`state_dir`).
STATE_DIR_ENV = "BESS_HIL_STATE_DIR"
#: The largest epoch (the freshness value carries it as 4 bytes).
MAX_EPOCH = 2**32 - 2
_FINGERPRINT_LABEL = b"bess-hil SecOC epoch of key\x00"


def rebuild(trunc: int, bits: int, ref: int) -> int:
    """The tick t with ``t % 2**bits == trunc`` in ``[ref + 2 - 2**bits, ref + 1]``."""
    size = 1 << bits
    top = ref + 1
    return top - ((top - trunc) % size)


def rebuild_wide(trunc: int, bits: int, ref: int) -> int:
    """The value nearest ``ref`` whose low ``bits`` bits are ``trunc`` (Sync's tick, epochs)."""
    size = 1 << bits
    half = size >> 1
    return ref + ((trunc - ref + half) % size) - half


class EpochStore:
    """One epoch in a small JSON file (``{"epoch": N}``), written 0600 without following links.

    :meth:`current` reads it (0 when there is none); :meth:`next` adds one, writes it back and
    returns it. A write goes to ``<path>.tmp``, created new (``O_CREAT | O_EXCL | O_NOFOLLOW``:
    never through a link planted there, which is removed, not followed), synced, then renamed
    over ``path``. A directory or a symbolic link at ``path`` (or a directory at the temporary
    path) is refused in one line (:class:`KeyFileError`), never read or written through.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def current(self) -> int:
        try:
            fd = os.open(self.path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK)
        except FileNotFoundError:
            return 0
        except OSError as exc:
            raise KeyFileError(_refusal(self.path, exc)) from None
        try:
            mode = os.fstat(fd).st_mode
            raw = os.read(fd, 4096) if stat.S_ISREG(mode) else None
        except OSError as exc:
            raise KeyFileError(f"{self.path}: unreadable epoch state: {exc.strerror}") from None
        finally:
            os.close(fd)
        if raw is None:
            what = "a directory" if stat.S_ISDIR(mode) else "not a regular file"
            raise KeyFileError(f"{self.path}: is {what}, not an epoch state file; remove it")
        try:
            data = json.loads(raw.decode("utf-8"))
        except ValueError as exc:
            raise KeyFileError(f"{self.path}: unreadable epoch state: {exc}") from None
        epoch = data.get("epoch") if isinstance(data, dict) else None
        if not isinstance(epoch, int) or isinstance(epoch, bool) or not 0 <= epoch <= MAX_EPOCH:
            raise KeyFileError(f"{self.path}: epoch must be an int in [0, 2^32 - 2]")
        return epoch

    def next(self) -> int:
        epoch = self.current() + 1
        if epoch > MAX_EPOCH:
            raise KeyFileError(f"{self.path}: the epoch is exhausted; new keys are needed")
        self.write(epoch)
        return epoch

    def write(self, epoch: int) -> None:
        """Store ``epoch`` (atomically, 0600, never through a link; see the class docstring)."""
        self.current()  # refuses a directory or a link at the path before anything is written
        tmp = self.path.with_name(self.path.name + ".tmp")
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
        try:
            try:
                fd = os.open(tmp, flags, 0o600)
            except FileExistsError:
                # a temporary file left by a crash, or a link planted there: removed, never
                # followed (unlink acts on the link itself), then created anew
                if stat.S_ISDIR(os.lstat(tmp).st_mode):
                    raise KeyFileError(
                        f"{tmp}: a directory is in the way of the epoch state; remove it"
                    ) from None
                os.unlink(tmp)
                fd = os.open(tmp, flags, 0o600)
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                json.dump({"epoch": epoch}, fh)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.path)
        except KeyFileError:
            raise
        except OSError as exc:
            raise KeyFileError(
                f"{self.path}: cannot write the epoch state: {exc.strerror}"
            ) from None
        _sync_dir(self.path.parent)


def fingerprint(key: bytes) -> str:
    """A key's fingerprint: the first 16 bytes of SHA-256 over a label and the key, in hex.

    It names the key's epoch state; it is not the key, and tells nothing of it (nor is it the
    key ID the log records, which is a 3-byte check value)."""
    return hashlib.sha256(_FINGERPRINT_LABEL + bytes(key)).hexdigest()[:32]


def state_dir() -> Path:
    """Where the epochs of key files' keys live: ``$BESS_HIL_STATE_DIR``, else
    ``$XDG_STATE_HOME/bess-hil``, else ``~/.local/state/bess-hil``."""
    env = os.environ.get(STATE_DIR_ENV)
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_STATE_HOME", "")
    base = Path(xdg) if os.path.isabs(xdg) else Path.home() / ".local" / "state"
    return base / "bess-hil"


def key_stores(prints: Iterable[str], directory: str | Path | None = None) -> list[EpochStore]:
    """One :class:`EpochStore` per key fingerprint: ``<state dir>/epoch-<fingerprint>.json``."""
    root = Path(directory) if directory is not None else state_dir()
    out = []
    for fp in sorted(set(prints)):
        if len(fp) != 32 or any(c not in "0123456789abcdef" for c in fp):
            raise ValueError(f"not a key fingerprint: {fp!r}")
        out.append(EpochStore(root / f"epoch-{fp}.json"))
    return out


def next_epoch(
    prints: Iterable[str],
    directory: str | Path | None = None,
    legacy: str | Path | None = None,
) -> int:
    """The epoch of a simulator start with the keys of fingerprints ``prints``
    (:meth:`dbc.secoc.keys.KeyRing.fingerprints`): one above the largest epoch any of them
    was used with (so no key ever sees an epoch twice, whatever file, copy, link or scenario it
    came through), written to each key's store before it is returned. ``legacy``: the
    ``<key file>.epoch`` of earlier versions, counted in when it exists (no longer written).
    Under a lock (``<state dir>/epoch.lock``): two simulators starting at once get different
    epochs."""
    root = Path(directory) if directory is not None else state_dir()
    stores = key_stores(prints, root)
    _make_dir(root)
    with _Lock(root / "epoch.lock"):
        epoch = max((s.current() for s in stores), default=0)
        if legacy is not None:
            epoch = max(epoch, EpochStore(legacy).current())
        epoch += 1
        if epoch > MAX_EPOCH:
            raise KeyFileError(f"{root}: the epoch of these keys is exhausted; new keys are needed")
        for store in stores:
            store.write(epoch)
    return epoch


def current_epoch(prints: Iterable[str], directory: str | Path | None = None) -> int:
    """The largest epoch the keys of fingerprints ``prints`` were used with (0: never), read
    without changing it: where a node starts (it adopts a newer one from an authenticated
    Sync, :data:`dbc.secoc.endpoint.EPOCH_PROBES` epochs ahead at most)."""
    root = Path(directory) if directory is not None else state_dir()
    return max((s.current() for s in key_stores(prints, root)), default=0)


def _make_dir(root: Path) -> None:
    try:
        os.makedirs(root, mode=0o700, exist_ok=True)
    except FileExistsError:
        pass
    except OSError as exc:
        raise KeyFileError(f"{root}: cannot create the state directory: {exc.strerror}") from None
    if not root.is_dir():
        raise KeyFileError(f"{root}: the state directory is not a directory (${STATE_DIR_ENV})")


class _Lock:
    """An exclusive ``flock`` on a lock file opened without following links."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.fd: int | None = None

    def __enter__(self) -> _Lock:
        flags = os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK
        try:
            self.fd = os.open(self.path, flags, 0o600)
        except OSError as exc:
            raise KeyFileError(_refusal(self.path, exc)) from None
        if not stat.S_ISREG(os.fstat(self.fd).st_mode):
            os.close(self.fd)
            raise KeyFileError(f"{self.path}: lock is not a regular file; remove it")
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX: no lock
            return self
        fcntl.flock(self.fd, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc) -> None:
        if self.fd is not None:
            os.close(self.fd)  # releases the lock
            self.fd = None


def _refusal(path: Path, exc: OSError) -> str:
    if exc.errno == errno.ELOOP:
        return f"{path}: is a symbolic link; the epoch state is never used through a link"
    if exc.errno == errno.EISDIR:
        return f"{path}: is a directory, not an epoch state file; remove it"
    return f"{path}: cannot open the epoch state: {exc.strerror}"


def _sync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
