"""The live view's two figures: latency from the bus to the WebSocket, and its cost unwatched.

1. **Latency** (real time): a Case 1 cut runs with ``--realtime --cycle-ms C`` on a ZeroMQ
   proxy of this process (``-i zmq -c ipc://...``) with ``--live 0``; this process listens on
   the proxy (a ``zmq`` bus: the wall time each frame is on the bus) and is a Foxglove client
   (subprotocol ``foxglove.sdk.v1``) subscribed to ``/can/<channel>``: the time each frame's
   message arrives on the WebSocket. A frame is matched by id and payload (in order); the
   latency is WebSocket arrival minus bus arrival, p50 / p99 / max over every frame (the
   simulator's own frames are logged as it sends them, so theirs can be a little below 0).
   The nodes are threads of the run's process, or with ``--processes`` processes of their own.
2. **Cost with no client** (lockstep): the whole Case 1 (10 h, 3601 ticks, the simulated bus)
   with and without ``--live 0``, alternately, ``--repeat`` times each (default 5); the best
   run wall time of each (the summary's "in X s wall") and their ratio; the two logs are
   compared byte for byte.

    python bench/bench_live.py [--cycle-ms 20] [--hours 1] [--repeat 5] [--processes]
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import re
import select
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict, deque

from bus_sim.zmqbus import Broker, ZmqBus
from hil_scenarios import shipped

BESS_HIL = [sys.executable, "-m", "bus_sim"]
CASE1 = str(shipped("case1"))
ENV = dict(os.environ, PYTHONUNBUFFERED="1")


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, round(q / 100 * (len(ordered) - 1))))]


def _url(proc: subprocess.Popen) -> str:
    assert proc.stderr is not None
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if select.select([proc.stderr], [], [], 0.1)[0]:
            line = proc.stderr.readline()
            found = re.search(r"live view on (ws://\S+)", line)
            if found:
                return found.group(1)
            if not line:
                break
    raise SystemExit(f"no live view URL: {proc.communicate()[1]}")


async def _client(url: str, arrivals: list[tuple[float, int, bytes]]) -> None:
    import websockets

    subs: dict[int, str] = {}
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
        while True:
            try:
                raw = await ws.recv()
            except websockets.ConnectionClosed:
                return
            now = time.monotonic()
            if isinstance(raw, str):
                msg = json.loads(raw)
                if msg["op"] == "advertise":
                    want = [c for c in msg["channels"] if c["topic"].startswith("/can/")]
                    for c in want:
                        subs[c["id"]] = c["topic"]
                    if want:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": c["id"], "channelId": c["id"]} for c in want]}))  # fmt: skip
            elif raw[0] == 1:
                frame = json.loads(bytes(raw[13:]))
                arrivals.append((now, frame["arbitration_id"], base64.b64decode(frame["data"])))


def latency(cycle_ms: float, hours: float, processes: bool = False) -> dict[str, float]:
    directory = tempfile.mkdtemp(prefix="bench-live-", dir="/tmp")
    try:
        with Broker(f"ipc://{directory}/bus") as broker:
            on_bus: dict[tuple[int, bytes], deque[float]] = defaultdict(deque)
            stop = threading.Event()
            bus = ZmqBus(broker.channel)

            def listen() -> None:
                while not stop.is_set():
                    msg = bus.recv(0.05)
                    if msg is not None:
                        on_bus[(msg.arbitration_id, bytes(msg.data))].append(time.monotonic())

            thread = threading.Thread(target=listen, daemon=True)
            thread.start()
            proc = subprocess.Popen(
                [*BESS_HIL, "run", CASE1, "-q", "-o", f"{directory}/rt.mcap", "-i", "zmq",
                 "-c", broker.channel, "--realtime", "--cycle-ms", str(cycle_ms),
                 "--duration-h", str(hours), "--live", "0", "--live-wait", "30",
                 *(["--processes"] if processes else [])],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
            )  # fmt: skip
            arrivals: list[tuple[float, int, bytes]] = []
            asyncio.run(_client(_url(proc), arrivals))
            out, err = proc.communicate(timeout=120)
            stop.set()
            thread.join(5)
            bus.shutdown()
            if proc.returncode:
                raise SystemExit(f"run failed: {out}{err}")
    finally:
        shutil.rmtree(directory, ignore_errors=True)
    lat = []
    for at, fid, data in arrivals:
        seen = on_bus.get((fid, data))
        if seen:
            lat.append(at - seen.popleft())
    if not lat:
        raise SystemExit("no frame matched")
    return {
        "frames": len(lat),
        "unmatched": len(arrivals) - len(lat),
        "p50_ms": percentile(lat, 50) * 1e3,
        "p99_ms": percentile(lat, 99) * 1e3,
        "max_ms": max(lat) * 1e3,
    }


def _wall(args: list[str]) -> float:
    out = subprocess.run([*BESS_HIL, "run", CASE1, "-q", *args], capture_output=True, text=True,
                         env=ENV, timeout=600, check=True).stdout  # fmt: skip
    found = re.search(r"in ([0-9.]+) s wall", out)
    if found is None:
        raise SystemExit(f"no wall time in: {out}")
    return float(found.group(1))


def cost(repeat: int) -> dict[str, float]:
    directory = tempfile.mkdtemp(prefix="bench-live-", dir="/tmp")
    try:
        plain, live = [], []
        for _ in range(repeat):
            plain.append(_wall(["-o", f"{directory}/plain.mcap"]))
            live.append(_wall(["-o", f"{directory}/live.mcap", "--live", "0"]))
        with open(f"{directory}/plain.mcap", "rb") as a, open(f"{directory}/live.mcap", "rb") as b:
            same = a.read() == b.read()
    finally:
        shutil.rmtree(directory, ignore_errors=True)
    return {"plain_s": min(plain), "live_s": min(live), "ratio": min(live) / min(plain),
            "identical": same}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cycle-ms", type=float, default=20.0)
    parser.add_argument("--hours", type=float, default=1.0, help="the real-time cut, h")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument(
        "--processes", action="store_true", help="the real-time run with node processes"
    )
    args = parser.parse_args()
    lat = latency(args.cycle_ms, args.hours, args.processes)
    where = "node processes" if args.processes else "node threads"
    print(
        f"latency bus -> WebSocket, real time (Case 1, {args.hours:g} h at {args.cycle_ms:g} ms, "
        f"{where}): "
        f"{lat['frames']} frames, p50 {lat['p50_ms']:.2f} ms, p99 {lat['p99_ms']:.2f} ms, "
        f"max {lat['max_ms']:.2f} ms ({lat['unmatched']} unmatched)"
    )
    c = cost(args.repeat)
    print(
        f"cost of --live with no client, lockstep (Case 1, 10 h, best of {args.repeat}): "
        f"{c['plain_s']:.2f} s without, {c['live_s']:.2f} s with: x{c['ratio']:.3f}; "
        f"logs {'identical' if c['identical'] else 'DIFFERENT'}"
    )


if __name__ == "__main__":
    main()
