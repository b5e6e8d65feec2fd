"""Twelve node processes and the simulator in real time, over ZeroMQ and python-can-remote.

Case 4 (12 BESSs) at ``--bitrate`` (default 1 Mbit/s) with its duration stretched so that the
run lasts ``--seconds`` of wall time at a ``--cycle-ms`` node cycle (default 60 s at 10 ms,
x1000): every node a ``bess-hil node --realtime`` process, the simulator in this process, the
bus ``--interface zmq`` (the ZeroMQ proxy, a native-code thread of this process, on a private
ipc:// endpoint), ``remote`` (the python-can-remote server, a virtual bus behind a websocket on
127.0.0.1, a process of its own) or ``both`` (default: one after the other in this run).

Prints per bus: frames/s carried, dropped frames (zmq: sequence gaps at every bus; E2E drops at
the simulator and the nodes, Cmd frames late or missed; target 0), period jitter p50/p99/max per
node timer and of the simulator (target p99 under 2 ms), and CPU use per process (from
/proc/<pid>/stat between the first and the last tick; the proxy's threads (its own and its
ZeroMQ I/O threads) from /proc/self/task/<tid>/stat, the simulator from resource.getrusage less
the proxy's threads).

``--fleet127``: instead, 127 node processes in lockstep over ipc:// running
hil_scenarios/fleet127.toml for ``--fleet-hours`` simulated (default 1 h): wall time, ticks/s,
and memory (resident set of the simulator and of every node process, sampled mid-run).

    python bench/bench_processes.py [--seconds 60] [--cycle-ms 10] [--interface both]
    python bench/bench_processes.py --fleet127 [--fleet-hours 1]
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
from contextlib import ExitStack
from pathlib import Path

from bus_sim.core.realtime import RealtimeOptions
from bus_sim.runners.processes import RemoteServer, run_processes
from bus_sim.zmqbus import Broker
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


def machine_ticks() -> tuple[int, int, int]:
    """(busy, idle, steal) clock ticks of all CPUs since boot, from the first line of /proc/stat
    (busy: user + nice + system + irq + softirq; idle: idle + iowait)."""
    with open("/proc/stat", encoding="ascii") as fh:
        f = [int(x) for x in fh.readline().split()[1:9]]
    return f[0] + f[1] + f[2] + f[5] + f[6], f[3] + f[4], f[7]


def self_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def thread_cpu_s(tid: int) -> float:
    """utime + stime of a thread of this process, s."""
    with open(f"/proc/self/task/{tid}/stat", encoding="ascii") as fh:
        stat = fh.read()
    fields = stat[stat.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def rss_mb(pid: int | str = "self") -> float:
    """Resident set of a process, MB (0 once it is gone)."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def stretched(
    scenario_path: Path, duration_h: float, out_dir: str, bitrate: int | None = None
) -> Path:
    text = scenario_path.read_text()
    new, count = re.subn(
        r"(?m)^(duration_h\s*=\s*)[0-9.eE+-]+", lambda m: f"{m.group(1)}{duration_h!r}", text
    )
    if count != 1:
        raise SystemExit(f"{scenario_path}: no single duration_h line to stretch")
    if bitrate is not None:
        new, count = re.subn(
            r"(?m)^(bitrate\s*=\s*)[0-9_]+", lambda m: f"{m.group(1)}{bitrate}", new
        )
        if count != 1:
            raise SystemExit(f"{scenario_path}: no single bitrate line to set")
    path = Path(out_dir) / scenario_path.name
    path.write_text(new)
    return path


def realtime_run(args, interface: str) -> dict:
    """One real-time run of ``--nodes-scenario`` on ``interface``; prints its figures."""
    base = load_scenario(shipped(args.nodes_scenario))
    cycle_s = args.cycle_ms / 1e3
    n_ticks = int(round(args.seconds / cycle_s))
    duration_h = n_ticks * base.timing.period_s / 3600.0
    with tempfile.TemporaryDirectory(prefix="bench-processes-") as tmp, ExitStack() as stack:
        path = stretched(Path(base.source), duration_h, tmp, args.bitrate)
        scenario = load_scenario(path)
        opts = RealtimeOptions.make(scenario, cycle_ms=args.cycle_ms)
        samples: dict[int, dict] = {}
        if interface == "zmq":
            broker = stack.enter_context(Broker(f"ipc://{tmp}/bus"))
            channel, what = broker.channel, "the ZeroMQ proxy (a thread of the simulator)"

            def server_cpu():
                return sum(thread_cpu_s(t) for t in broker.thread_ids)
        else:
            server = stack.enter_context(RemoteServer())
            channel, what = server.url, "python-can-remote on 127.0.0.1 (its own process)"

            def server_cpu():
                return proc_cpu_s(server.proc.pid)

        def sample(tick, nodes):
            if tick in (0, n_ticks):
                now = time.monotonic()
                cpu = {nid: proc_cpu_s(n.pid) for nid, n in nodes.items()}
                cpu["proxy" if interface == "zmq" else "server"] = server_cpu()
                cpu["simulator"] = self_cpu_s() - (cpu.get("proxy") or 0.0)
                samples[tick] = {"wall": now, "cpu": cpu, "machine": machine_ticks()}

        print(
            f"\n== {interface}: {scenario.n} node processes + simulator over {what}, real time "
            f"x{opts.time_scale:g}, {args.cycle_ms:g} ms period, {scenario.timing.bitrate} bit/s, "
            f"{n_ticks} ticks ({args.seconds:g} s wall, {duration_h:.2f} h simulated); "
            f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}",
            flush=True,
        )
        run = run_processes(
            scenario,
            os.path.join(tmp, "bench.mcap"),
            interface=interface,
            channel=channel,
            realtime=opts,
            on_tick=sample,
            startup_timeout_s=120.0,
        )
    result, report = run.result, run.realtime
    wall = result.wall_s
    node_drops = 0
    seq_lost = 0
    for node in run.nodes:
        err = node.stderr_text()
        m = re.search(r"(\d+) dropped", err)
        node_drops += int(m.group(1)) if m else 0
        m = re.search(r"zmq bus: .* (\d+) lost", err)
        seq_lost += int(m.group(1)) if m else 0
    for line in run.messages:
        m = re.search(r"simulator bus: .* (\d+) lost", line)
        seq_lost += int(m.group(1)) if m else 0
    late = sum(r.late for r in report.nodes.values())
    missed = sum(r.missed for r in report.nodes.values())
    sim_drops = sum(result.drops.values())
    n = scenario.n
    offered = (n + 1 + n * (2 + 2 / 10)) / (scenario.timing.period_s / opts.time_scale)
    print(
        f"frames carried: {result.frames} in {wall:.1f} s = {result.frames / wall:,.0f} frames/s "
        f"(offered: {offered:,.0f} frames/s = Meas + Sync + Est + Cmd + (Diag + Heartbeat)/10 per tick)"
    )
    seq = (
        f"{seq_lost} lost (sequence gaps at every bus)"
        if interface == "zmq"
        else "no sequence numbers"
    )
    print(
        f"dropped frames: {seq}; {sim_drops} at the simulator, {node_drops} at the nodes (E2E); "
        f"Cmd late {late}, missed {missed} of {sum(r.on_time for r in report.nodes.values()) + late + missed}"
        f"; nodes lost/rejoined: {len(run.lost)}"
    )
    print(report.format())
    p99s = [r.timer["jitter_ms"]["p99"] for r in report.nodes.values() if r.timer]
    worst = max(p99s) if p99s else math.nan
    median = sorted(p99s)[len(p99s) // 2] if p99s else math.nan
    print(
        f"period jitter p99: worst node {worst:.2f} ms, median node {median:.2f} ms, simulator "
        f"{report.sim_jitter()['p99']:.2f} ms (target < 2 ms: {'met' if worst < 2.0 else 'MISSED'})"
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
            + f"; total {total:.0f} % of {os.cpu_count() * 100} %",
            flush=True,
        )
        busy, idle, steal = (y - x for x, y in zip(a["machine"], b["machine"]))
        span_ticks = max(busy + idle + steal, 1)
        node_cpu = [v for k, v in cpu_rows.items() if k.isdigit()]
        per_tick_ms = (
            sum(node_cpu) / len(node_cpu) / 100.0 * (args.cycle_ms) if node_cpu else math.nan
        )
        cpu_rows["machine_busy"] = 100.0 * busy / span_ticks
        cpu_rows["machine_steal"] = 100.0 * steal / span_ticks
        print(
            f"machine (/proc/stat, all CPUs): busy {100.0 * busy / span_ticks:.0f} %, idle "
            f"{100.0 * idle / span_ticks:.0f} %, stolen by the host {100.0 * steal / span_ticks:.0f} %; "
            f"a node process costs {per_tick_ms:.2f} ms of CPU per tick",
            flush=True,
        )
    return {
        "interface": interface,
        "frames": result.frames,
        "wall_s": wall,
        "frames_per_s": result.frames / wall,
        "seq_lost": seq_lost if interface == "zmq" else None,
        "sim_drops": sim_drops,
        "node_drops": node_drops,
        "late": late,
        "missed": missed,
        "jitter_p99_worst_ms": worst,
        "realtime": report.as_dict(),
        "cpu_percent": cpu_rows,
    }


def fleet_run(hours: float) -> dict:
    """127 node processes in lockstep over ipc:// (fleet127) for ``hours`` simulated."""
    base = load_scenario(shipped("fleet127"))
    with tempfile.TemporaryDirectory(prefix="bench-fleet-") as tmp:
        scenario = load_scenario(stretched(Path(base.source), hours, tmp))
        mem: dict[str, float] = {}
        mid = scenario.timing.n_ticks // 2

        def sample(tick, nodes):
            if tick == mid:
                rss = [rss_mb(n.pid) for n in nodes.values()]
                mem.update(simulator=rss_mb(), nodes=sum(rss), node_max=max(rss), node_min=min(rss))

        print(
            f"\n== fleet127: {scenario.n} node processes in lockstep over zmq ipc://, "
            f"{hours:g} h simulated ({scenario.timing.n_ticks + 1} ticks), {os.cpu_count()} CPUs, "
            f"load average {os.getloadavg()[0]:.1f}",
            flush=True,
        )
        t0 = time.monotonic()
        run = run_processes(
            scenario, os.path.join(tmp, "fleet.mcap"), on_tick=sample,
            startup_timeout_s=900.0, reply_timeout_s=30.0,
        )  # fmt: skip
        total_s = time.monotonic() - t0
    r = run.result
    lost = [m for m in run.messages if ("lost" in m or "exited" in m) and "sequence" not in m]
    seq = [m for m in run.messages if "simulator bus" in m]
    print(
        f"wall: {total_s:.1f} s in all (start-up of {scenario.n} processes included), "
        f"{r.wall_s:.1f} s for {r.ticks} ticks = {r.ticks / max(r.wall_s, 1e-9):.1f} ticks/s, "
        f"{r.frames / max(r.wall_s, 1e-9):,.0f} frames/s; timeouts {r.timeouts}, nodes lost "
        f"{len(run.lost)}; {seq[0] if seq else ''}"
    )
    if mem:
        print(
            f"memory (resident, mid-run): simulator {mem['simulator']:.0f} MB, node processes "
            f"{mem['nodes']:,.0f} MB in all ({mem['node_min']:.0f}..{mem['node_max']:.0f} MB "
            f"each), total {mem['simulator'] + mem['nodes']:,.0f} MB",
            flush=True,
        )
    for line in lost[:5]:
        print(line)
    return {"wall_total_s": total_s, "wall_ticks_s": r.wall_s, "ticks": r.ticks, "frames": r.frames,
            "timeouts": r.timeouts, "lost": len(run.lost), "memory_mb": mem}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes-scenario", default="case4", help="shipped scenario (default case4)")
    ap.add_argument("--seconds", type=float, default=60.0, help="wall time of the run")
    ap.add_argument("--cycle-ms", type=float, default=10.0, help="node and simulator period")
    ap.add_argument("--bitrate", type=int, default=1_000_000, help="bit/s (default 1 Mbit/s)")
    ap.add_argument("--interface", choices=("zmq", "remote", "both"), default="both")
    ap.add_argument("--fleet127", action="store_true", help="127 nodes in lockstep instead")
    ap.add_argument("--fleet-hours", type=float, default=1.0, help="simulated hours of fleet127")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args()
    if args.fleet127:
        out = fleet_run(args.fleet_hours)
    else:
        kinds = ("zmq", "remote") if args.interface == "both" else (args.interface,)
        out = [realtime_run(args, kind) for kind in kinds]
        if len(out) == 2:
            z, r = out
            print(
                f"\nsame run, zmq vs remote: {z['frames_per_s']:,.0f} vs {r['frames_per_s']:,.0f} "
                f"frames/s carried; Cmd missed {z['missed']} vs {r['missed']}; worst node jitter "
                f"p99 {z['jitter_p99_worst_ms']:.2f} vs {r['jitter_p99_worst_ms']:.2f} ms; proxy "
                f"{z['cpu_percent'].get('proxy', math.nan):.1f} % vs server "
                f"{r['cpu_percent'].get('server', math.nan):.1f} % CPU"
            )
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
