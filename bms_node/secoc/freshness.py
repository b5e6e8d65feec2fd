"""Freshness values: (epoch, tick, seq), never repeated within a run, per data ID.

- *tick*: the Sync tick a frame belongs to (the simulator's tick counter; a node takes it from
  the last Sync it authenticated). Est(k), Cmd(k) and Meas(k) all carry tick k: one frame per
  data ID per tick. *seq*: frames of one data ID within a tick (NMT commands; 0 otherwise).
- *epoch*: the simulator's start counter (a SecOC "trip counter"). A run with a key file takes
  it from an :class:`EpochStore` next to the key file, incremented before the first Sync; a
  run with simulation keys uses :data:`SIMULATION_EPOCH` (recorded in the log). A new epoch
  makes every earlier frame stale: a restarted simulator opens no replay window.

A frame carries only the low ``bits`` bits of its tick; :func:`rebuild` gives the full tick
nearest below the receiver's reference (its last authenticated Sync tick, plus one: a Meas
of tick k arrives just before Sync k).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from bms_node.errors import KeyFileError

#: The epoch of a run with simulation keys (an earlier run is modelled as epoch 0).
SIMULATION_EPOCH = 1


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
    """The simulator's epoch in a small JSON file (``<key file>.epoch``), written 0600.

    :meth:`next` reads the last epoch, adds one, writes it back (atomically: a temporary file
    renamed over the old) and returns it, so every simulator start has a new epoch.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def current(self) -> int:
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return 0
        except (OSError, ValueError) as exc:
            raise KeyFileError(f"{self.path}: unreadable epoch store: {exc}") from exc
        epoch = data.get("epoch") if isinstance(data, dict) else None
        if not isinstance(epoch, int) or not 0 <= epoch < 2**32 - 1:
            raise KeyFileError(f"{self.path}: epoch must be an int in [0, 2^32 - 2]")
        return epoch

    def next(self) -> int:
        epoch = self.current() + 1
        tmp = self.path.with_name(self.path.name + ".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump({"epoch": epoch}, fh)
        os.replace(tmp, self.path)
        return epoch
