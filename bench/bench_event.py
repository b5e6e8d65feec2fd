"""Periodic against event-triggered Est on the simulated bus: Case 1, Case 4, fleet127.

    python bench/bench_event.py [case[:periodic|:event] ...]   (default: case1 case4 fleet127)

Per case both runs (``[communication] est = "periodic"`` and ``"event"``, the shipped
``*_event.toml`` or Case 4 with the Case 1 trigger), each ``run_simbus`` with its MCAP log, the
metrics read back from the log (event: every node's estimate per tick from ``/node/state``):
Est frames sent, offered load of the inter-node channel per tick (exact stuffing; mean and
worst tick), steady-state errors against their bounds, a2 spread, max |xi| and escapes. Prints
a Markdown table (README "Event-triggered Est").
"""

from __future__ import annotations

import re
import sys
import tempfile
import time
from pathlib import Path

from bus_sim.analysis.outcome import evaluate_log
from bus_sim.runners import run_simbus
from hil_scenarios import shipped
from hil_scenarios.loader import loads_scenario

EVENT_TABLE = '\n[communication]\nest = "event"\nsigma = 0.24\nmax_silence = 60\n'


def texts(case: str) -> dict[str, str]:
    """The periodic and the event-triggered scenario text of ``case``."""
    if case == "case4":
        base = shipped("case4").read_text()
        return {"periodic": base, "event": base + EVENT_TABLE}
    event = shipped(f"{case}_event").read_text()
    return {
        "periodic": re.sub(r'est = "event"', 'est = "periodic"', event, count=1),
        "event": event,
    }


def measure(case: str, mode: str, text: str, out: Path) -> dict:
    sc = loads_scenario(text, source=f"{case}_{mode}.toml", name=f"{case}_{mode}")
    path = str(out / f"{case}_{mode}.mcap")
    t0 = time.perf_counter()
    run = run_simbus(sc, path)
    wall = time.perf_counter() - t0
    outcome = evaluate_log(path, run)
    m = outcome.metrics
    report = run.bus[0]
    return {
        "case": case,
        "mode": mode,
        "est": run.result.frame_counts["Est"],
        "load_mean": report.offered_mean,
        "load_worst": report.offered_worst,
        "late": report.stats.late if hasattr(report.stats, "late") else 0,
        "late_cmds": run.result.timeouts,
        "m": m,
        "verdict": outcome.verdict(),
        "wall": wall,
        "bitrate": sc.timing.bitrate,
    }


def row(r: dict) -> str:
    m = r["m"]
    verdict = r["verdict"]
    return (
        f"| {r['case']} | {r['mode']} | {r['est']:,} | {r['bitrate'] // 1000} kbit/s: "
        f"{100 * r['load_mean']:.1f} % / {100 * r['load_worst']:.1f} % | "
        f"{m.err_power:.2e} ({m.bound_power:.0e}) | {m.err_soc:.2e} ({m.bound_soc:.0e}) | "
        f"{m.reach_spread_min:.3f} | {m.max_xi_power:.3f} / {m.max_xi_soc:.3f} | "
        f"{m.violations} | {r['late_cmds']} | {verdict} |"
    )


def main(argv: list[str]) -> int:
    cases = argv or ["case1", "case4", "fleet127"]
    print("| case | Est | Est frames | inter-node load mean / worst tick | |Phat - Pa| (bound) "
          "| |Ehat - Ea| (bound) | a2 spread (min) | max |xi| power / SoC | escapes "
          "| late Cmd | paper bounds |")  # fmt: skip
    print("|---|---|---:|---|---|---|---:|---|---:|---:|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for case in cases:  # "case" (both runs) or "case:periodic" / "case:event" (one)
            case, _, only = case.partition(":")
            runs = [(m, t) for m, t in texts(case).items() if only in ("", m)]
            results = [measure(case, mode, text, Path(tmp)) for mode, text in runs]
            for r in results:
                print(row(r), flush=True)
            if len(results) == 2:
                ratio = results[0]["est"] / max(results[1]["est"], 1)
                print(f"|  | ratio | {ratio:.2f}x fewer |  |  |  |  |  |  |  |  |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
