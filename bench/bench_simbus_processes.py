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

Prints each figure and the ratios simulated bus / proxy.

    python bench/bench_simbus_processes.py [--frames 50000] [--hours 0.5] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=50_000, help="frames of the throughput run")
    ap.add_argument("--hours", type=float, default=0.5, help="Case 4 cut of the tick run, h")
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
    if args.json:
        Path(args.json).write_text(json.dumps({"throughput": tp, "tick": tc}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
