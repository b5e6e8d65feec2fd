"""Benchmark: MCAP (bess-hil plugin) against python-can's BLF, same frames, same run.

Prints write and read rates (frames/s) and file bytes per frame for both formats, and the
ratios MCAP/BLF. MCAP rows: the plugin default (one ``bess_hil.CanFrame`` JSON message per
frame), the same with message indexes (as run logs are written, for Foxglove), and the compact
form (``frames_per_message=256``: ``bess_hil.CanFrameBatch``, 256 frames per message). The frames look like a bess-hil bus capture: 8-byte classic frames from
8 nodes (CANopen-style ids), timestamps of a 2 kHz bus at 1 us resolution with jitter.
Two payload kinds: ``random`` (8 random bytes: worst case for compression) and ``signals``
(slowly varying signal values, as the nodes send).

    python bench/bench_mcap.py [--frames 200000] [--repeat 5]

Each figure is the best of ``--repeat`` rounds; a round runs every format once, in turn.
Reading consumes every message (counted, then dropped) for both formats.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import random
import struct
import sys
import tempfile
import time

import can

from bus_sim.mcap_can import McapReader, McapWriter

#: frames per MCAP message of the compact form (``bess_hil.CanFrameBatch``)
COMPACT = 256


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


def bench(frames: list[can.Message], repeat: int, tmp: str, label: str) -> None:
    n = len(frames)
    blf = os.path.join(tmp, f"{label}.blf")
    formats = [
        ("BLF (python-can)", blf, lambda: can.BLFWriter(blf), lambda: can.BLFReader(blf)),
    ]
    for index, per_message in ((False, 1), (True, 1), (False, COMPACT)):
        path = os.path.join(tmp, f"{label}{'-idx' if index else ''}-{per_message}.mcap")
        if per_message > 1:
            name = f"MCAP compact ({per_message}/msg)"
        else:
            name = "MCAP + msg index" if index else "MCAP (plugin default)"
        formats.append(
            (
                name,
                path,
                (
                    lambda p=path, i=index, n=per_message: McapWriter(
                        p, message_index=i, frames_per_message=n
                    )
                ),
                (lambda p=path: McapReader(p)),
            )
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
    print(f"{'format':26} {'write fr/s':>12} {'read fr/s':>12} {'bytes/frame':>12}")
    for name, (w, r, b) in results.items():
        print(f"{name:26} {w:12,.0f} {r:12,.0f} {b:12.2f}")
    bw, br, bb = results["BLF (python-can)"]
    for name, (w, r, b) in results.items():
        if name.startswith("MCAP"):
            print(f"{name:26} / BLF: write x{w / bw:.2f}, read x{r / br:.2f}, size x{b / bb:.2f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200_000)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--payload", choices=("random", "signals", "both"), default="both")
    args = parser.parse_args(argv)
    print(f"python {sys.version.split()[0]}, python-can {can.__version__}")
    with tempfile.TemporaryDirectory() as tmp:
        for payload in ("random", "signals") if args.payload == "both" else (args.payload,):
            bench(make_frames(args.frames, payload), args.repeat, tmp, payload)
    return 0


if __name__ == "__main__":
    sys.exit(main())
