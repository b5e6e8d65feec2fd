"""Hostile frames against Case 1, and damaged logs read back: the figures of docs/hostile.md.

Part 1: each hostile kind of :mod:`bus_sim.faults.hostile` is injected into Case 1 (lockstep, in
process, python-can's virtual bus) and compared with the clean run: frames sent, dropped by
reason (the nodes' checkers and the simulator's), Syncs the simulator did not send, converter
limits and watchdog trips, and the largest change of any node's estimate (Phat, Ehat from the
Est frames), of any set-point (Cmd frames) and of any SoC (the plant) against the clean run.

Part 2: the clean run's log is damaged (a flipped byte in the first chunk, in a middle chunk,
in a record's framing with the summary cut off, a cut) and read back through
``bus_sim.logs.log_trace.load_run``: messages and bytes recovered, ticks of the trace.

Usage::

    python bench/hostile_frames.py [--duration-h H] [--kinds a,b] [--out DIR]
"""

from __future__ import annotations

import argparse
import re
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
from mcap.reader import SeekingReader

from bus_sim.faults import hostile
from bus_sim.logs.log_trace import load_run
from bus_sim.mcaplog import iter_json
from bus_sim.mcaplog.reader import McapFile
from bus_sim.runners import run_in_loop
from hil_scenarios import shipped
from hil_scenarios.loader import loads_scenario


def scenario(duration_h: float):
    text = shipped("case1").read_text()
    text = re.sub(r"duration_h = [0-9.]+", f"duration_h = {duration_h}", text)
    return loads_scenario(text, source=str(shipped("case1")), name="case1")


def figures(path: Path) -> dict:
    """The per-tick arrays the comparison needs, by tick."""
    run = load_run(str(path))
    tr = run.trace
    ticks = np.rint(tr.t / run.scenario.timing.period_h).astype(int)
    truth = {rec["tick"]: rec["soc"] for _, _, rec in iter_json(str(path), "/sim/truth")}
    return {
        "ticks": ticks,
        "phat": tr.phat,
        "ehat": tr.ehat,
        "power": tr.power,
        "soc": np.array([truth[k] for k in sorted(truth)]),
        "truth_ticks": np.array(sorted(truth)),
    }


def largest_change(a: dict, b: dict) -> dict:
    """max |a - b| of the estimates, set-points (over the ticks both logged) and SoC."""
    common, ia, ib = np.intersect1d(a["ticks"], b["ticks"], return_indices=True)
    out = {}
    for name in ("phat", "ehat", "power"):
        out[name] = float(np.max(np.abs(a[name][ia] - b[name][ib]))) if common.size else np.nan
    _, ta, tb = np.intersect1d(a["truth_ticks"], b["truth_ticks"], return_indices=True)
    out["soc"] = float(np.max(np.abs(a["soc"][ta] - b["soc"][tb])))
    out["est"] = max(out["phat"], out["ehat"])
    out["missing_ticks"] = int(b["ticks"].size - common.size)
    return out


def attack(sc, kind: str | None, out: Path):
    path = out / f"{kind or 'clean'}.mcap"
    inject = None if kind is None else hostile.make(kind, sc, seed=1)
    t0 = time.perf_counter()
    result = run_in_loop(sc, str(path), reply_timeout_s=2.0, inject=inject)
    return path, result, time.perf_counter() - t0


def drops_text(result) -> str:
    reasons: Counter = Counter()
    for c in result.node_drops.values():
        reasons.update({f"node:{k}": v for k, v in c.items()})
    reasons.update({f"sim:{k}": v for k, v in result.drops.items()})
    if result.foreign_syncs:
        reasons["sim:foreign_sync"] = result.foreign_syncs
    return ", ".join(f"{k} {v}" for k, v in sorted(reasons.items())) or "-"


def part1(sc, kinds, out: Path) -> None:
    clean_path, clean, wall = attack(sc, None, out)
    base = figures(clean_path)
    cmd_clean = clean.frame_counts["Cmd"]
    print(f"Case 1, {sc.timing.duration_h:g} h, {sc.timing.n_ticks + 1} ticks; clean run "
          f"{wall:.1f} s, {cmd_clean} Cmd frames\n")  # fmt: skip
    header = (
        f"{'kind':16} {'frames':>7} {'Cmd':>6} {'max dEst':>9} {'max dCmd':>9} {'max dSoC':>9} "
        f"{'limits':24} dropped by reason"
    )
    print(header)
    print("-" * len(header))
    for kind in kinds:
        path, result, _ = attack(sc, kind, out)
        fig = figures(path)
        d = largest_change(fig, base)
        limits = ", ".join(f"{k} {v}" for k, v in sorted(result.plant.items())) or "-"
        extra = f" [timeouts {result.timeouts}]" if result.timeouts else ""
        print(
            f"{kind:16} {result.injected:7d} {result.frame_counts['Cmd']:6d} {d['est']:9.2e} "
            f"{d['power']:9.2e} {d['soc']:9.2e} {limits:24} {drops_text(result)}{extra}"
        )
    print(f"\n(clean run: converter limits {dict(clean.plant) or '-'})")
    return clean_path


def _chunks(path: Path) -> list:
    with open(path, "rb") as f:
        summary = SeekingReader(f).get_summary()
    return sorted(summary.chunk_indexes, key=lambda ci: ci.chunk_start_offset)


def _count(path: Path) -> tuple[int, list]:
    mf = McapFile(str(path))
    try:
        n = sum(1 for _ in mf.messages(lambda c, s: True))
        return n, list(mf.damaged)
    finally:
        mf.close()


def part2(clean_path: Path, out: Path) -> None:
    data = clean_path.read_bytes()
    chunks = _chunks(clean_path)
    total, _ = _count(clean_path)
    mid = chunks[len(chunks) // 2]
    summary_start = max(ci.chunk_start_offset + ci.chunk_length for ci in chunks)
    cases = {
        "byte flipped in the first chunk": [(chunks[0].chunk_start_offset + 500, None)],
        "byte flipped in a middle chunk": [(mid.chunk_start_offset + 500, None)],
        "chunk length flipped, summary cut": [(mid.chunk_start_offset + 3, summary_start)],
        "cut at 60 % of the file": [(None, int(len(data) * 0.6))],
        "middle chunk flipped and cut at 80 %": [(mid.chunk_start_offset + 500, int(len(data) * 0.8))],
    }  # fmt: skip
    n_ticks = load_run(str(clean_path)).trace.t.size
    print(
        f"\nDamaged logs: clean log {len(data):,} bytes, {total:,} messages, {len(chunks)} chunks,"
    )
    print(f"{n_ticks} ticks\n")
    print(f"{'damage':38} {'messages read':>16} {'bytes kept':>16} {'ticks':>6}  what was lost")
    for name, edits in cases.items():
        buf = bytearray(data)
        for flip, cut in edits:
            if flip is not None:
                buf[flip] ^= 0x5A
            if cut is not None:
                buf = buf[:cut]
        path = out / "damaged.mcap"
        path.write_bytes(bytes(buf))
        n, damaged = _count(path)
        lost_bytes = sum(d.length for d in damaged) + (len(data) - len(buf))
        try:
            ticks = str(load_run(str(path)).trace.t.size)
        except Exception as exc:  # noqa: BLE001 - a figure of the table
            ticks = f"error: {exc}"
        lost = "; ".join(d.describe() for d in damaged) or "-"
        print(
            f"{name:38} {n:7,} ({n / total:5.1%}) {len(data) - lost_bytes:9,} "
            f"({1 - lost_bytes / len(data):5.1%}) {ticks:>6}  {lost}"
        )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration-h", type=float, default=10.0)
    ap.add_argument("--kinds", default=",".join(hostile.KINDS))
    ap.add_argument("--out", help="folder for the logs (default: a temporary one)")
    args = ap.parse_args(argv)
    sc = scenario(args.duration_h)
    kinds = [k for k in args.kinds.split(",") if k]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out or tmp)
        out.mkdir(parents=True, exist_ok=True)
        clean = part1(sc, kinds, out)
        part2(clean, out)


if __name__ == "__main__":
    main()
