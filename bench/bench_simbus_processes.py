"""The simulated bus across processes against the plain ZeroMQ proxy, in the same run.

1. **Frames per second through the medium across processes**: one sender process and one
   receiver process, ``--frames`` 8-byte classic frames, (a) on the simulated bus hosted by
   this process (:class:`bus_sim.simnet.MediumHost`, a free-running medium: every frame is
   arbitrated, timed at the bitrate, counted and delivered by the host, in Python), then
   (b) through the zmq interface's proxy (:class:`bus_sim.zmqbus.Broker`, native code). Both
   on a private ipc:// endpoint; the rate is frames / (first send .. last arrival).
2. **The wall-clock cost of a lockstep tick with 12 node processes**: Case 4 (12 BESSs) cut to
   ``--hours`` (default 0.5 h, 181 ticks) with ``run --processes`` on the hosted simulated bus
   (the answer barrier per Sync) and on the ZeroMQ proxy (the simulator waits for the
   answers): the ticks' wall time / ticks (start-up excluded).

3. **Real time with 12 node processes**: Case 4 cut to ``--rt-hours`` (default 1 h, 361 ticks)
   with ``run --processes --realtime --cycle-ms`` ``--cycle-ms`` (default 20) on the hosted
   simulated bus on the wall clock (the host's thread takes the nodes' frames, the medium's
   thread delivers each when its last bit has left the wire) and on the ZeroMQ proxy: the
   frames per second delivered, the simulator process's CPU time per tick (its engine, the
   host's and the medium's threads, or the proxy's), its late firings, the nodes' deadline
   misses and late or missed set-points; on the simulated bus also the medium thread's CPU per
   frame, how late it delivered after the EOF and the wire's load per second.

Prints each figure and the ratios simulated bus / proxy.

    python bench/bench_simbus_processes.py [--frames 50000] [--hours 0.5] [--rt-hours 1]
        [--cycle-ms 20] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROLE_CODE = r"""
import json, sys, time, can
role, iface, channel, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
kw = {"ready_timeout": 20}
bus = can.Bus(interface=iface, channel=channel, **kw)
print("ready", flush=True)
if role == "send":
    sys.stdin.readline()
    t0 = time.time()
    for i in range(n):
        bus.send(can.Message(arbitration_id=0x100 + (i & 0x3FF), data=i.to_bytes(8, "little"),
                             is_extended_id=False))
    print(json.dumps({"t0": t0}), flush=True)
    time.sleep(2.0)
else:
    got, first, last = 0, None, None
    while got < n:
        msg = bus.recv(10.0)
        if msg is None:
            break
        got += 1
        last = time.time()
        first = first or last
    print(json.dumps({"got": got, "first": first, "last": last}), flush=True)
bus.shutdown()
"""


def _pair(interface: str, channel: str, frames: int) -> dict:
    """One sender and one receiver process on ``channel``; frames/s and frames received."""
    cmd = [sys.executable, "-c", ROLE_CODE]
    rx = subprocess.Popen([*cmd, "recv", interface, channel, str(frames)],
                          stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert rx.stdout is not None and rx.stdout.readline().strip() == "ready"
    tx = subprocess.Popen([*cmd, "send", interface, channel, str(frames)],
                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert tx.stdout is not None and tx.stdin is not None
    assert tx.stdout.readline().strip() == "ready"
    time.sleep(0.3)
    tx.stdin.write("go\n")
    tx.stdin.flush()
    sent = json.loads(tx.stdout.readline())
    got = json.loads(rx.communicate(timeout=600)[0].strip().splitlines()[-1])
    tx.wait(30)
    span = (got["last"] or sent["t0"]) - sent["t0"]
    return {"frames": frames, "received": got["got"], "span_s": span,
            "frames_per_s": got["got"] / span if span > 0 else 0.0}  # fmt: skip


def throughput(frames: int) -> dict:
    from bus_sim.simbus import Medium
    from bus_sim.simnet import MediumHost
    from bus_sim.zmqbus import Broker, private_channel

    out = {}
    with tempfile.TemporaryDirectory(prefix="bench-simnet-") as tmp:
        endpoint = f"ipc://{tmp}/wire"
        medium = Medium("bess0", bitrate=1_000_000, clock="sim")
        with MediumHost(endpoint, medium) as host:
            host.start()
            out["simbus"] = _pair("simbus", endpoint, frames)
            out["simbus"]["medium_frames"] = medium.stats.frames
            host.stop()
        with Broker(private_channel(tmp)) as broker:
            out["zmq"] = _pair("zmq", broker.channel, frames)
    return out


def tick_cost(hours: float) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from scenario_files import shortened

    from bus_sim.runners import run
    from hil_scenarios.loader import load_scenario

    out = {}
    with tempfile.TemporaryDirectory(prefix="bench-simnet-") as tmp:
        sc = load_scenario(str(shortened("case4", Path(tmp), hours)))
        for interface in ("simbus", "zmq"):
            t0 = time.monotonic()
            res = run(sc, f"{tmp}/{interface}.mcap", interface=interface, processes=True)
            total = time.monotonic() - t0
            r = res.result
            out[interface] = {"ticks": r.ticks, "ticks_wall_s": r.wall_s, "total_s": total,
                              "ms_per_tick": r.wall_s / r.ticks * 1e3, "frames": r.frames,
                              "late_cmds": r.timeouts}  # fmt: skip
    return out


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def realtime_cost(hours: float, cycle_ms: float) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from scenario_files import shortened

    from bus_sim.core.realtime import RealtimeOptions
    from bus_sim.runners import run
    from hil_scenarios.loader import load_scenario

    out = {}
    with tempfile.TemporaryDirectory(prefix="bench-simnet-") as tmp:
        sc = load_scenario(str(shortened("case4", Path(tmp), hours)))
        opts = RealtimeOptions.make(sc, cycle_ms=cycle_ms)
        for interface in ("simbus", "zmq"):
            cpu0 = _cpu_s()
            res = run(sc, f"{tmp}/rt-{interface}.mcap", interface=interface, processes=True,
                      realtime=opts)  # fmt: skip
            cpu = _cpu_s() - cpu0  # start-up included (the boot-up wait costs little CPU)
            r, rt = res.result, res.realtime
            assert rt is not None
            nodes = rt.nodes.values()
            f = {"ticks": r.ticks, "wall_s": r.wall_s, "frames": r.frames,
                 "frames_per_s": r.frames / r.wall_s, "sim_cpu_s": cpu,
                 "sim_cpu_ms_per_tick": cpu / r.ticks * 1e3, "sim_late": rt.sim_late,
                 "deadline_misses": sum(n.deadline_misses or 0 for n in nodes),
                 "cmd_late": sum(n.late for n in nodes),
                 "cmd_missed": sum(n.missed for n in nodes),
                 "lost": len(res.lost)}  # fmt: skip
            if res.bus:
                wire = res.bus[0].to_dict()
                f.update({k: wire[k] for k in ("medium_cpu_per_frame_s", "delivery_lag_mean_s",
                                               "delivery_lag_max_s", "late_frames")})  # fmt: skip
                f["load_mean"] = res.bus[0].stats.load_mean
            out[interface] = f
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=50_000, help="frames of the throughput run")
    ap.add_argument("--hours", type=float, default=0.5, help="Case 4 cut of the tick run, h")
    ap.add_argument(
        "--rt-hours", type=float, default=1.0, help="Case 4 cut of the real-time run, h"
    )
    ap.add_argument("--cycle-ms", type=float, default=20.0, help="real-time cycle, ms")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args()
    tp = throughput(args.frames)
    for name in ("simbus", "zmq"):
        f = tp[name]
        print(f"1->1 {name:6s}: {f['frames_per_s']:10,.0f} frames/s "
              f"({f['received']} of {f['frames']} received in {f['span_s']:.2f} s)")  # fmt: skip
    ratio = tp["simbus"]["frames_per_s"] / max(tp["zmq"]["frames_per_s"], 1e-9)
    print(f"simulated bus / proxy: {ratio:.2f} of the proxy's rate")
    tc = tick_cost(args.hours)
    for name in ("simbus", "zmq"):
        f = tc[name]
        print(f"12 node processes, {name:6s}: {f['ms_per_tick']:.2f} ms per lockstep tick "
              f"({f['ticks']} ticks in {f['ticks_wall_s']:.1f} s; {f['total_s']:.1f} s with "
              f"start-up; {f['frames']} frames, {f['late_cmds']} late Cmd)")  # fmt: skip
    cost = tc["simbus"]["ms_per_tick"] / max(tc["zmq"]["ms_per_tick"], 1e-9)
    print(f"simulated bus / proxy: {cost:.2f} x the proxy's tick cost")
    rt = realtime_cost(args.rt_hours, args.cycle_ms)
    for name in ("simbus", "zmq"):
        f = rt[name]
        print(f"12 node processes, real time {args.cycle_ms:g} ms, {name:6s}: "
              f"{f['frames_per_s']:,.0f} frames/s, simulator CPU {f['sim_cpu_ms_per_tick']:.2f} ms "
              f"per tick ({f['ticks']} ticks in {f['wall_s']:.1f} s; {f['sim_late']} firings late, "
              f"{f['deadline_misses']} node deadline misses, {f['cmd_late']} late and "
              f"{f['cmd_missed']} missed Cmd, {f['lost']} lost)")  # fmt: skip
        if "medium_cpu_per_frame_s" in f:
            print(f"  wall-clock medium: load mean {f['load_mean']:.1%}, "
                  f"{f['medium_cpu_per_frame_s'] * 1e6:.1f} us CPU per frame, delivery after "
                  f"the EOF mean {f['delivery_lag_mean_s'] * 1e3:.3f} ms, max "
                  f"{f['delivery_lag_max_s'] * 1e3:.3f} ms, {f['late_frames']} late frames")  # fmt: skip
    cost = rt["simbus"]["sim_cpu_ms_per_tick"] / max(rt["zmq"]["sim_cpu_ms_per_tick"], 1e-9)
    print(f"simulated bus / proxy: {cost:.2f} x the proxy's simulator CPU per real-time tick")
    if args.json:
        figures = {"throughput": tp, "tick": tc, "realtime": rt}
        Path(args.json).write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
