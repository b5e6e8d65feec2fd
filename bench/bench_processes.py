"""Twelve node processes and the simulator over python-can-remote on loopback, in real time.

Case 4 (12 BESSs) with its duration stretched so that the run lasts ``--seconds`` of wall time
at a ``--cycle-ms`` node cycle (default 60 s at 10 ms, x1000): every node a ``bess-hil node
--realtime`` process, the simulator in this process, the python-can-remote server (a virtual
bus behind a websocket on 127.0.0.1) a process of its own.

Prints: frames/s carried, dropped frames (E2E drops at the simulator and the nodes, Cmd frames
late or missed; target 0), period jitter p50/p99/max per node timer and of the simulator (target
p99 under 2 ms), and CPU use per process (from /proc/<pid>/stat between the first and the last
tick; the simulator from resource.getrusage).

    python bench/bench_processes.py [--nodes-scenario case4] [--seconds 60] [--cycle-ms 10]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import resource
import sys
import tempfile
import time
from pathlib import Path

from bus_sim.core.realtime import RealtimeOptions
from bus_sim.runners.processes import RemoteServer, run_processes
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario

CLK_TCK = os.sysconf("SC_CLK_TCK")


def proc_cpu_s(pid: int) -> float | None:
    """utime + stime of a running process, seconds (None once it is gone)."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            stat = fh.read()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # fields 14 and 15 of stat(5)


def self_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def stretched(scenario_path: Path, duration_h: float, out_dir: str) -> Path:
    text = scenario_path.read_text()
    new, count = re.subn(
        r"(?m)^(duration_h\s*=\s*)[0-9.eE+-]+", lambda m: f"{m.group(1)}{duration_h!r}", text
    )
    if count != 1:
        raise SystemExit(f"{scenario_path}: no single duration_h line to stretch")
    path = Path(out_dir) / scenario_path.name
    path.write_text(new)
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes-scenario", default="case4", help="shipped scenario (default case4)")
    ap.add_argument("--seconds", type=float, default=60.0, help="wall time of the run")
    ap.add_argument("--cycle-ms", type=float, default=10.0, help="node and simulator period")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args()

    base = load_scenario(shipped(args.nodes_scenario))
    cycle_s = args.cycle_ms / 1e3
    n_ticks = int(round(args.seconds / cycle_s))
    duration_h = n_ticks * base.timing.period_s / 3600.0
    with tempfile.TemporaryDirectory(prefix="bench-processes-") as tmp:
        scenario = load_scenario(stretched(Path(base.source), duration_h, tmp))
        opts = RealtimeOptions.make(scenario, cycle_ms=args.cycle_ms)
        samples: dict[int, dict] = {}

        def sample(tick, nodes):
            if tick in (0, n_ticks):
                now = time.monotonic()
                cpu = {nid: proc_cpu_s(n.pid) for nid, n in nodes.items()}
                cpu["server"] = proc_cpu_s(server.proc.pid)
                cpu["simulator"] = self_cpu_s()
                samples[tick] = {"wall": now, "cpu": cpu}

        print(
            f"{scenario.n} node processes + simulator over python-can-remote on 127.0.0.1, real "
            f"time x{opts.time_scale:g}, {args.cycle_ms:g} ms period, {n_ticks} ticks "
            f"({args.seconds:g} s wall, {duration_h:.2f} h simulated); {os.cpu_count()} CPUs",
            flush=True,
        )
        with RemoteServer() as server:
            run = run_processes(
                scenario,
                os.path.join(tmp, "bench.mcap"),
                interface="remote",
                channel=server.url,
                realtime=opts,
                on_tick=sample,
                startup_timeout_s=120.0,
            )
    result, report = run.result, run.realtime
    wall = result.wall_s
    node_drops = 0
    for node in run.nodes:
        m = re.search(r"(\d+) dropped", node.stderr_text())
        node_drops += int(m.group(1)) if m else 0
    late = sum(r.late for r in report.nodes.values())
    missed = sum(r.missed for r in report.nodes.values())
    sim_drops = sum(result.drops.values())
    n = scenario.n
    offered = (n + 1 + n * (2 + 2 / 10)) / (scenario.timing.period_s / opts.time_scale)
    print(
        f"frames carried: {result.frames} in {wall:.1f} s = {result.frames / wall:,.0f} frames/s "
        f"(offered: {offered:,.0f} frames/s = Meas + Sync + Est + Cmd + (Diag + Heartbeat)/10 per tick)"
    )
    print(
        f"dropped frames: {sim_drops} at the simulator, {node_drops} at the nodes (E2E); "
        f"Cmd late {late}, missed {missed} of {sum(r.on_time for r in report.nodes.values()) + late + missed}"
        f"; nodes lost/rejoined: {len(run.lost)}"
    )
    print(report.format())
    p99s = [r.timer["jitter_ms"]["p99"] for r in report.nodes.values() if r.timer]
    worst = max(p99s) if p99s else math.nan
    print(
        f"period jitter p99: worst node {worst:.2f} ms, median node "
        f"{sorted(p99s)[len(p99s) // 2]:.2f} ms, simulator {report.sim_jitter()['p99']:.2f} ms "
        f"(target < 2 ms: {'met' if worst < 2.0 else 'MISSED'})"
    )
    cpu_rows = {}
    if 0 in samples and n_ticks in samples:
        a, b = samples[0], samples[n_ticks]
        span = b["wall"] - a["wall"]
        for key in a["cpu"]:
            c0, c1 = a["cpu"][key], b["cpu"].get(key)
            if c0 is None or c1 is None:
                continue
            cpu_rows[str(key)] = 100.0 * (c1 - c0) / span
        total = sum(cpu_rows.values())
        print(
            "CPU per process over the run (% of one core): "
            + ", ".join(f"{k} {v:.1f}" for k, v in cpu_rows.items())
            + f"; total {total:.0f} % of {os.cpu_count() * 100} %"
        )
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "frames": result.frames,
                    "wall_s": wall,
                    "frames_per_s": result.frames / wall,
                    "sim_drops": sim_drops,
                    "node_drops": node_drops,
                    "late": late,
                    "missed": missed,
                    "realtime": report.as_dict(),
                    "cpu_percent": cpu_rows,
                },
                indent=1,
                default=str,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
