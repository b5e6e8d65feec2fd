"""Benchmark: lockstep CAN-in-the-loop runs against the bare python-can virtual bus.

``python -m bus_sim.bench [case1 case4 ...]`` runs each shipped case in lockstep with MCAP
logging and prints wall time, simulated hours per wall second, frames per second and the peak
memory, then carries the same frames (same counts per tick, same handshake: Meas + Sync out,
wait for every node's Cmd) between the same number of bare ``can.Bus`` objects and threads, with
no estimator, plant, codec or log, and prints the ratio. Figures, not assertions.
"""

from __future__ import annotations

import resource
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import can

from bms_node.codec import get_codec
from bus_sim.runners import run_in_loop
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario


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


def bench(name: str) -> None:
    scenario = load_scenario(shipped(name))
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / f"{name}.mcap"
        started = time.perf_counter()
        result = run_in_loop(scenario, str(log))
        wall = time.perf_counter() - started
        size = log.stat().st_size
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    bare_wall, bare_frames = _bare(scenario.n, result.ticks)
    sim_h = (result.ticks - 1) * scenario.timing.period_h
    print(
        f"{name}: {scenario.n} nodes, {result.ticks} ticks, {sim_h:g} h simulated\n"
        f"  bess-hil lockstep + MCAP : {wall:7.2f} s wall, {sim_h / wall:7.2f} sim-h/s, "
        f"{result.frames / wall:9.0f} frames/s, log {size / 1e6:.1f} MB "
        f"({size / result.frames:.1f} B/frame), peak RSS {peak_mb:.0f} MB\n"
        f"  bare python-can virtual  : {bare_wall:7.2f} s wall, "
        f"{bare_frames / bare_wall:9.0f} frames/s ({bare_frames} frames)\n"
        f"  ratio ours / bare        : {wall / bare_wall:7.2f}x"
    )


def main(argv: list[str]) -> int:
    for name in argv or ["case1", "case4"]:
        bench(name)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
