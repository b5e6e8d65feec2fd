"""Benchmark: lockstep CAN-in-the-loop runs on the simulated bus and on python-can's virtual bus.

``python -m bus_sim.bench [--quick]`` prints, all figures from this one run (wall seconds on
this machine, CPU seconds of this process next to them, as other work on the machine inflates
wall time):

1. per-tick cost on the simulated bus with the MCAP log at 12, 32, 64 and 127 nodes (the first
   n nodes of ``fleet127`` on a seeded random graph of the same mean degree, the paper's
   gains), and the 127 / 12 ratio;
2. the full ``fleet127`` run as ``bess-hil run`` does it (10 h, lockstep, log and printed
   summary, in a child process): wall time and peak memory, and its ratio to
   ``bess-hil simulate`` (the vectorised reference, no CAN) of the same scenario;
3. Case 1 and Case 4 on the simulated bus and on python-can's virtual bus (one thread per
   node), the ratio (wall; the CPU-time ratio beside it: on a machine busy with other work a
   run with more threads gets more of the cores, which moves the wall ratio); and the
   virtual-bus run against bare python-can virtual transport of the same frames (same counts
   per tick, no estimator, plant, codec or log);
4. ``fleet127`` on one channel at 250 kbit/s, 500 kbit/s and 1 Mbit/s and at 500 kbit/s with
   the plant channel (100 ms cycle): offered load mean / worst per tick and channel (exact
   stuffing), late frames and late Est frames, set-points that missed their tick, the
   metrics.

``--quick``: shorter runs (2 h instead of 10 h where a full run is not the point).
"""

from __future__ import annotations

import re
import resource
import subprocess
import sys
import tempfile
import threading
import time
import uuid
import warnings
from pathlib import Path

import can

from bus_sim.runners import run_in_loop
from bus_sim.runners.simbus_lockstep import run_simbus
from dbc.codec import get_codec
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario, loads_scenario
from hil_scenarios.model import Scenario


def _bare(n_nodes: int, n_ticks: int, heartbeat_ticks: int = 10) -> tuple[float, int]:
    """Wall time and frame count of the same traffic on bare virtual buses."""
    codec = get_codec()
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    sim = can.Bus(interface="virtual", channel=channel)
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(n_nodes)]
    ids = list(range(1, n_nodes + 1))
    meas = [codec.encode("Meas", i, {"SoC": 0.5, "Load": 0.06}) for i in ids]
    sync = codec.encode("Sync", None, {"Tick": 0, "PeriodMs": 10000})
    est = [codec.encode("Est", i, {"PowerEstimate": 0.06, "SocEstimate": 0.5}) for i in ids]
    diag = [
        codec.encode(
            "Diag",
            i,
            {
                "MaxXiPower": 0.5,
                "MaxXiSoc": 0.5,
                "FunnelViolations": 0,
                "DroppedFrames": 0,
                "Neighbours": 2,
            },
        )
        for i in ids
    ]
    hb = [codec.encode("Heartbeat", i, {"NodeState": 5}) for i in ids]
    cmd = [codec.encode("Cmd", i, {"PowerSetpoint": 0.06, "Mode": 1}) for i in ids]
    cmd_ids = {m.arbitration_id for m in cmd}
    stop = threading.Event()

    def node(idx: int) -> None:
        bus, tick = buses[idx], 0
        while not stop.is_set():
            msg = bus.recv(0.05)
            if msg is None or msg.arbitration_id != 0x080:
                continue
            bus.send(est[idx])
            if tick % heartbeat_ticks == 0:
                bus.send(diag[idx])
                bus.send(hb[idx])
            bus.send(cmd[idx])
            tick += 1

    threads = [threading.Thread(target=node, args=(i,), daemon=True) for i in range(n_nodes)]
    for t in threads:
        t.start()
    frames = 0
    started = time.perf_counter()
    for _ in range(n_ticks):
        for m in meas:
            sim.send(m)
        sim.send(sync)
        frames += n_nodes + 1
        pending = n_nodes
        while pending:
            msg = sim.recv(5.0)
            if msg is None:
                raise RuntimeError("bare transport stalled")
            frames += 1
            if msg.arbitration_id in cmd_ids:
                pending -= 1
    wall = time.perf_counter() - started
    stop.set()
    for t in threads:
        t.join()
    for b in [sim, *buses]:
        b.shutdown()
    return wall, frames


def fleet(n: int, hours: float | None = None, bitrate: int | None = None):
    """The first ``n`` nodes of fleet127 (random graph of fleet127's mean degree), optionally
    cut to ``hours`` and at ``bitrate``."""
    path = shipped("fleet127")
    text = path.read_text()
    head, *blocks = text.split("[[nodes]]")
    head = head.replace("p = 0.03", f"p = {0.03 * 126 / max(n - 1, 1):.6g}")
    if hours is not None:
        head = head.replace("duration_h = 10.0", f"duration_h = {hours:g}")
    if bitrate is not None:
        head = re.sub(r"bitrate = \d+", f"bitrate = {bitrate}", head)
    body = "[[nodes]]".join(["", *blocks[:n]])
    return loads_scenario(head + body, str(path), base_dir=path.parent, name=f"fleet{n}")


def _timed(fn, *args, **kwargs):
    wall0, cpu0 = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - wall0, time.process_time() - cpu0


def per_tick(hours: float) -> None:
    print(f"1. per-tick cost, simulated bus + MCAP log, {hours:g} h runs (fleet127 subsets)")
    print("   nodes  ticks  frames/tick   wall ms/tick   CPU ms/tick")
    costs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in (12, 32, 64, 127):
            sc = fleet(n, hours)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # 127 nodes overload 500 kbit/s in Diag ticks
                run, wall, cpu = _timed(run_simbus, sc, str(Path(tmp) / f"f{n}.mcap"))
            ticks = run.result.ticks
            costs[n] = (wall / ticks, cpu / ticks)
            print(
                f"   {n:5d}  {ticks:5d}  {run.result.frames / ticks:11.0f}   "
                f"{wall / ticks * 1e3:12.2f}   {cpu / ticks * 1e3:11.2f}"
            )
    print(
        f"   127 / 12 nodes: {costs[127][0] / costs[12][0]:.1f}x wall, "
        f"{costs[127][1] / costs[12][1]:.1f}x CPU (target <= 12x)"
    )


def _child(args: list[str]) -> tuple[float, float, str]:
    """Wall s, peak RSS MB and stdout of ``bess-hil ARGS`` in a child process."""
    code = "import sys; from bus_sim.cli import main; sys.exit(main(sys.argv[1:]))"
    started = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, check=False
    )
    wall = time.perf_counter() - started
    if proc.returncode not in (0, 1):
        raise RuntimeError(f"bess-hil {' '.join(args)} failed: {proc.stderr.strip()}")
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return wall, peak, proc.stdout


def full_fleet() -> None:
    print("2. fleet127, 10 h lockstep on the simulated bus, MCAP log and printed summary")
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "fleet127.mcap"
        wall, peak, out = _child(["run", str(shipped("fleet127")), "-q", "-o", str(log)])
        size = log.stat().st_size
        sim_wall, _, _ = _child(["simulate", str(shipped("fleet127"))])
    first = out.splitlines()[0] if out else ""
    print(f"   bess-hil run      : {wall:7.2f} s wall (target < 120 s), peak RSS {peak:.0f} MB "
          f"(target < 500 MB), log {size / 1e6:.1f} MB")  # fmt: skip
    print(f"                       {first}")
    print(f"   bess-hil simulate : {sim_wall:7.2f} s wall; run / simulate {wall / sim_wall:.1f}x")


def cases(hours: float | None) -> None:
    what = "full runs" if hours is None else f"{hours:g} h runs"
    print(f"3. simulated bus vs python-can virtual bus ({what}, MCAP log)")
    for name in ("case1", "case4"):
        sc = load_scenario(shipped(name))
        if hours is not None:
            text = sc.text.replace("duration_h = 10.0", f"duration_h = {hours:g}")
            sc = loads_scenario(text, str(sc.source), base_dir=Path(sc.source).parent, name=name)
        with tempfile.TemporaryDirectory() as tmp:
            sim, sim_wall, sim_cpu = _timed(run_simbus, sc, str(Path(tmp) / "s.mcap"))
            virt, virt_wall, virt_cpu = _timed(run_in_loop, sc, str(Path(tmp) / "v.mcap"))
        bare_wall, bare_frames = _bare(sc.n, virt.ticks)
        print(
            f"   {name}: {sc.n} nodes, {virt.ticks} ticks, {virt.frames} frames\n"
            f"     simbus  : {sim_wall:7.2f} s wall, {sim_cpu:7.2f} s CPU, "
            f"{sim.result.frames / sim_wall:9.0f} frames/s\n"
            f"     virtual : {virt_wall:7.2f} s wall, {virt_cpu:7.2f} s CPU, "
            f"{virt.frames / virt_wall:9.0f} frames/s; simbus {virt_wall / sim_wall:.1f}x faster "
            f"(target >= 3x; CPU {virt_cpu / sim_cpu:.1f}x)\n"
            f"     bare python-can virtual transport of the same frames: {bare_wall:.2f} s; "
            f"virtual run / bare {virt_wall / bare_wall:.2f}x, simbus run / bare "
            f"{sim_wall / bare_wall:.2f}x"
        )


def fleet_text_plant(sc: Scenario) -> Scenario:
    text = sc.text.replace("[timing]\n", "[timing]\nplant_channel = true\n", 1)
    return loads_scenario(text, str(sc.source), base_dir=Path(sc.source).parent, name=sc.name)


def overload(hours: float) -> None:
    from bus_sim.analysis.outcome import evaluate_log

    print(f"4. fleet127, 100 ms cycle, {hours:g} h")
    est = {get_codec().frame_id("Est", nid) for nid in range(1, 128)}
    for bitrate, plant in ((250_000, False), (500_000, False), (500_000, True), (1_000_000, False)):
        sc = fleet(127, hours, bitrate)
        if plant:
            sc = fleet_text_plant(sc)
        with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            log = str(Path(tmp) / "o.mcap")
            run, wall, _ = _timed(run_simbus, sc, log)
            outcome = evaluate_log(log, run)
            m = outcome.metrics
            metrics = (
                f"max |xi| {m.max_xi_power:.3g}/{m.max_xi_soc:.3g}, |Phat-Pa| "
                f"{m.err_power:.3g}, |sum P - sum D| {m.mismatch:.3g}"
                if m is not None
                else "no metrics"
            ) + f"; verdict: {outcome.verdict()}"
        where = " + plant channel" if plant else ""
        print(
            f"   {bitrate // 1000:4d} kbit/s{where}: Cmd {run.result.frame_counts['Cmd']}, "
            f"set-points late {run.result.timeouts}, frames replaced "
            f"{run.bus[0].overwritten}; {wall:.1f} s wall"
        )
        for rep in run.bus:
            stats = rep.stats
            late_est = sum(1 for f in stats.late_log if f.arbitration_id in est)
            print(
                f"     {stats.channel}: offered load mean {rep.offered_mean:.1%}, worst "
                f"{rep.offered_worst:.1%}; late frames {stats.late_frames} (Est {late_est}, max "
                f"{stats.max_lateness_s * 1e3:.1f} ms)"
            )
        print(f"     metrics: {metrics}")


def main(argv: list[str]) -> int:
    quick = "--quick" in argv
    per_tick(0.5)
    full_fleet()
    cases(2.0 if quick else None)
    overload(1.0 if quick else 2.0)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
