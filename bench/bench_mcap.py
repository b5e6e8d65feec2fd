"""Benchmark: MCAP through the ``mcap`` library against the former hand-written path and BLF.

Same frames, same run. Prints write and read rates (frames/s) and file bytes per frame of:

- python-can's BLF;
- bess-hil's MCAP path (:mod:`bus_sim.mcaplog`, records by the ``mcap`` package; every file has
  message indexes): one ``bess_hil.CanFrame`` JSON message per frame, and the compact form
  (``frames_per_message=256``: ``bess_hil.CanFrameBatch``);
- the hand-written MCAP writer/reader it replaced, checked out of git at bench time
  (``git show REV:bus_sim/mcap_can.py`` into a temporary directory, ``--old-rev``, default
  06213e6, so no copy stays in the package), with message indexes (as the library path) and
  without (its former plugin default);

and the ratios to BLF and library / hand-written. ``--profile`` then shows where the library
path's write and read time goes (cProfile's own time per group of functions: the ``mcap``
package, our JSON codec, our glue, python-can's ``can.Message``, zstd; a built-in such as
``struct.pack`` counts in the group of its caller). The frames look like a bess-hil bus capture:
8-byte classic frames from 8 nodes (CANopen-style ids), timestamps of a 2 kHz bus at 1 us
resolution with jitter. Two payload kinds: ``random`` (8 random bytes: worst case for
compression) and ``signals`` (slowly varying signal values, as the nodes send).

    python bench/bench_mcap.py [--frames 200000] [--repeat 5] [--profile]

Each figure is the best of ``--repeat`` rounds; a round runs every format once, in turn.
Reading consumes every message (counted, then dropped) for all formats.
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import importlib.util
import math
import os
import pstats
import random
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can

from bus_sim.mcaplog import McapReader, McapWriter

#: frames per MCAP message of the compact form (``bess_hil.CanFrameBatch``)
COMPACT = 256

#: the last commit with the hand-written MCAP writer and reader (bus_sim/mcap_can.py)
OLD_REV = "06213e6"

REPO = Path(__file__).resolve().parent.parent


def load_old_module(rev: str, tmp: str):
    """The hand-written ``bus_sim/mcap_can.py`` of ``rev``, imported from a temporary copy."""
    try:
        text = subprocess.run(
            ["git", "-C", str(REPO), "show", f"{rev}:bus_sim/mcap_can.py"],
            capture_output=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        raise SystemExit(f"cannot check out bus_sim/mcap_can.py of {rev} from git: {exc}") from exc
    path = Path(tmp) / "old_mcap_can.py"
    path.write_bytes(text)
    spec = importlib.util.spec_from_file_location("old_mcap_can", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def make_frames(n: int, payload: str, seed: int = 1) -> list[can.Message]:
    rng = random.Random(seed)
    frames = []
    t = 1_700_000_000.0
    for i in range(n):
        t += rng.uniform(0.0, 0.001)  # 2 kHz mean rate
        node = rng.randrange(1, 9)
        base = (0x180, 0x200, 0x280)[i % 3]
        if payload == "random":
            data = rng.randbytes(8)
        else:
            tick = i // 24
            data = struct.pack("<HhhBB", tick & 0xFFFF, 5000 - tick // 10, node * 100, i & 0xF, 0)
        frames.append(
            can.Message(
                timestamp=round(t, 6),
                arbitration_id=base + node,
                is_extended_id=False,
                data=data,
                channel="can0",
            )
        )
    return frames


def timed(func) -> float:
    gc.collect()
    t0 = time.perf_counter()
    func()
    return time.perf_counter() - t0


def write_with(writer_factory, frames):
    def run():
        writer = writer_factory()
        on_message = writer.on_message_received
        for msg in frames:
            on_message(msg)
        writer.stop()

    return run


def read_with(reader_factory, expected: int):
    def run():
        count = 0
        for _msg in reader_factory():
            count += 1
        if count != expected:
            raise SystemExit(f"read {count} frames, expected {expected}")

    return run


def bench(frames: list[can.Message], repeat: int, tmp: str, label: str, old) -> None:
    n = len(frames)

    def mcap(name, writer, reader=McapReader):
        path = os.path.join(tmp, f"{label}-{len(formats)}.mcap")
        formats.append((name, path, lambda: writer(path), lambda: reader(path)))

    blf = os.path.join(tmp, f"{label}.blf")
    formats = [("BLF (python-can)", blf, lambda: can.BLFWriter(blf), lambda: can.BLFReader(blf))]
    mcap("library", lambda p: McapWriter(p))
    mcap(f"library compact {COMPACT}", lambda p: McapWriter(p, frames_per_message=COMPACT))
    if old is not None:
        mcap(
            "hand-written + msg idx",
            lambda p: old.McapWriter(p, message_index=True),
            old.McapReader,
        )
        mcap("hand-written, no idx", lambda p: old.McapWriter(p), old.McapReader)
        mcap(
            f"hand-written compact {COMPACT}",
            lambda p: old.McapWriter(p, message_index=True, frames_per_message=COMPACT),
            old.McapReader,
        )
    # rounds alternate the formats, so that load from other processes hits all of them alike
    best_write = dict.fromkeys((f[0] for f in formats), math.inf)
    best_read = dict.fromkeys((f[0] for f in formats), math.inf)
    sizes = {}
    for _ in range(repeat):
        for name, path, make_writer, make_reader in formats:
            best_write[name] = min(best_write[name], timed(write_with(make_writer, frames)))
            sizes[name] = os.path.getsize(path)
            best_read[name] = min(best_read[name], timed(read_with(make_reader, n)))
    results = {
        name: (n / best_write[name], n / best_read[name], sizes[name] / n) for name in best_write
    }
    print(f"\n{label}: {n} frames of 8 bytes")
    print(f"{'format':28} {'write fr/s':>12} {'read fr/s':>12} {'bytes/frame':>12}")
    for name, (w, r, b) in results.items():
        print(f"{name:28} {w:12,.0f} {r:12,.0f} {b:12.2f}")
    bw, br, bb = results["BLF (python-can)"]
    for name, (w, r, b) in results.items():
        if name != "BLF (python-can)":
            print(f"{name:28} / BLF: write x{w / bw:.2f}, read x{r / br:.2f}, size x{b / bb:.2f}")
    for new, former in (
        ("library", "hand-written + msg idx"),
        (f"library compact {COMPACT}", f"hand-written compact {COMPACT}"),
    ):
        if former in results:
            (w, r, b), (w0, r0, b0) = results[new], results[former]
            print(
                f"{new:28} / {former}: write x{w / w0:.2f}, read x{r / r0:.2f}, size x{b / b0:.2f}"
            )


def _under(module) -> str:
    return os.path.dirname(os.path.abspath(module.__file__)) + os.sep


def _groups() -> tuple[tuple[str, str], ...]:
    """cProfile groups: (label, directory or file whose functions count there)."""
    import mcap

    import bus_sim.mcaplog
    import bus_sim.mcaplog.codec

    return (
        ("our JSON codec (bus_sim/mcaplog/codec.py)", bus_sim.mcaplog.codec.__file__),
        ("our writer/reader glue (bus_sim/mcaplog)", _under(bus_sim.mcaplog)),
        ("mcap package (records, chunks, indexes)", _under(mcap)),
        ("python-can (can.Message, MessageWriter)", _under(can)),
    )


def profile(frames: list[can.Message], tmp: str) -> None:
    """Where the library path's time goes: cProfile's own time per group of functions."""
    path = os.path.join(tmp, "profile.mcap")
    groups = _groups()
    for what, run in (
        ("write", write_with(lambda: McapWriter(path), frames)),
        ("read", read_with(lambda: McapReader(path), len(frames))),
    ):
        prof = cProfile.Profile()
        prof.runcall(run)
        stats = pstats.Stats(prof).stats
        shares: dict[str, float] = {}

        def group_of(file: str) -> str:
            return next((label for label, where in groups if file.startswith(where)), "the rest")

        for (file, _line, func), (_cc, _nc, tottime, _ct, callers) in stats.items():
            if file != "~":
                shares[group_of(file)] = shares.get(group_of(file), 0.0) + tottime
            elif "compress" in func:
                shares["zstd (de)compression"] = shares.get("zstd (de)compression", 0.0) + tottime
            else:  # a built-in (struct, BytesIO, json, ...): counted where it was called from
                for caller, (_c, _n, t, _cum) in callers.items():
                    shares[group_of(caller[0])] = shares.get(group_of(caller[0]), 0.0) + t
        total = sum(shares.values())
        print(f"\nlibrary path, {what}, {len(frames)} frames: {total:.2f} s under cProfile")
        for group, t in sorted(shares.items(), key=lambda kv: -kv[1]):
            print(f"  {t / total:6.1%}  {group}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200_000)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--payload", choices=("random", "signals", "both"), default="both")
    parser.add_argument("--old-rev", default=OLD_REV, help="git revision of the hand-written path")
    parser.add_argument("--no-old", action="store_true", help="leave the hand-written path out")
    parser.add_argument("--profile", action="store_true", help="where the library path's time goes")
    args = parser.parse_args(argv)
    from importlib.metadata import version

    print(f"python {sys.version.split()[0]}, python-can {can.__version__}, mcap {version('mcap')}")
    with tempfile.TemporaryDirectory() as tmp:
        old = None if args.no_old else load_old_module(args.old_rev, tmp)
        for payload in ("random", "signals") if args.payload == "both" else (args.payload,):
            bench(make_frames(args.frames, payload), args.repeat, tmp, payload, old)
        if args.profile:
            profile(make_frames(args.frames, "signals"), tmp)
    return 0


if __name__ == "__main__":
    sys.exit(main())
