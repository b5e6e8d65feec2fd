"""The zmq interface alone: frames/s through the ZeroMQ proxy between processes.

Two runs, each a proxy (:class:`bus_sim.zmqbus.Broker`, a thread of this process) on a private
ipc:// endpoint (``--tcp``: tcp://127.0.0.1), one sender process and R receiver processes:

- one to one (R = 1), then one to twelve (R = 12, ``--fanout``);
- ``--mode bus``: sender and receivers are ``can.Bus(interface="zmq")`` (python-can messages
  built and decoded, sequence gaps counted); ``--mode raw``: the same bytes on bare pyzmq
  sockets, no python-can (what ZeroMQ itself costs); ``--mode both`` (default) runs both, so
  the difference is the Python cost per frame.

Every receiver subscribes to everything, gets all ``--frames`` frames (8-byte classic frames)
and reports its first and last arrival, frames lost (sequence gaps; raw mode: counted the same
way from the wire header) and CPU seconds. Printed per run: sender rate, delivered frames/s
per receiver and aggregate (R x frames / span from the first send to the last arrival), lost
frames (target 0), CPU of the sender, of the receivers and of the proxy (its thread and its
ZeroMQ I/O threads, /proc/self/task/<tid>/stat): where the time goes.

    python bench/bench_zmq_transport.py [--frames 200000] [--fanout 12] [--mode both] [--tcp]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import socket
import subprocess
import sys
import tempfile
import time

CLK_TCK = os.sysconf("SC_CLK_TCK")


def thread_cpu_s(tid: int) -> float:
    """utime + stime of a thread of this process, s."""
    with open(f"/proc/self/task/{tid}/stat", encoding="ascii") as fh:
        stat = fh.read()
    fields = stat[stat.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


# ---------------------------------------------------------------------- child roles
def raw_ready(ctx, channel: str, pub=None, sub=None) -> None:
    """The bus's probe on bare sockets: a probe of our own came back through the proxy, so
    our subscriptions reached it and our publisher has the subscriptions made before."""
    import zmq

    from bus_sim.zmqbus import endpoints
    from bus_sim.zmqbus.framing import PROBE_TOPIC, probe

    ep = endpoints(channel)
    own_pub, own_sub = pub is None, sub is None
    if own_pub:
        pub = ctx.socket(zmq.PUB)
        pub.connect(ep.pub)
    if own_sub:
        sub = ctx.socket(zmq.SUB)
        sub.connect(ep.sub)
    me = os.urandom(8)
    sub.subscribe(PROBE_TOPIC + me)
    while True:
        pub.send(probe(me))
        if sub.poll(20) and sub.recv()[:12] == PROBE_TOPIC + me:
            break
    sub.unsubscribe(PROBE_TOPIC + me)
    for sock, own in ((pub, own_pub), (sub, own_sub)):
        if own:
            sock.close(0)


def receiver(channel: str, frames: int, mode: str) -> None:
    import can
    import zmq

    from bus_sim.zmqbus import endpoints
    from bus_sim.zmqbus.framing import HEADER, KEY_LEN, PROBE_TOPIC
    from bus_sim.zmqbus.sequence import GapCounter

    got = 0
    if mode == "bus":
        bus = can.Bus(interface="zmq", channel=channel)
        print("ready", flush=True)
        first = None
        c0 = cpu_s()
        while got < frames:
            msg = bus.recv(5.0)
            if msg is None:
                break
            if first is None:
                first = time.time()
            got += 1
        last = time.time()
        lost = bus.frames_lost
        bus.shutdown()
    else:
        ctx = zmq.Context()
        sub = ctx.socket(zmq.SUB)
        sub.rcvhwm = 1_000_000
        sub.connect(endpoints(channel).sub)
        sub.subscribe(b"")
        raw_ready(ctx, channel, sub=sub)
        print("ready", flush=True)
        gaps = GapCounter()
        first = None
        c0 = cpu_s()
        unpack = HEADER.unpack_from
        while got < frames:
            if not sub.poll(5000):
                break
            body = sub.recv()
            if body[:4] == PROBE_TOPIC:
                continue
            if first is None:
                first = time.time()
            gaps.see(body[:KEY_LEN], unpack(body)[2])
            got += 1
        last = time.time()
        lost = gaps.lost
        sub.close(0)
        ctx.term()
    out = {"got": got, "first": first, "last": last, "lost": lost, "cpu": cpu_s() - c0}
    print(json.dumps(out), flush=True)


def sender(channel: str, frames: int, mode: str) -> None:
    import can
    import zmq

    from bus_sim.zmqbus import endpoints, framing

    msg = can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False)
    if mode == "bus":
        bus = can.Bus(interface="zmq", channel=channel)
        print("ready", flush=True)
        sys.stdin.readline()  # go
        c0, t0 = cpu_s(), time.time()
        for _ in range(frames):
            bus.send(msg)
        t1 = time.time()
        bus.shutdown()  # lingers until the queue is out
    else:
        ctx = zmq.Context()
        pub = ctx.socket(zmq.PUB)
        pub.sndhwm = 1_000_000
        pub.connect(endpoints(channel).pub)
        raw_ready(ctx, channel, pub=pub)
        print("ready", flush=True)
        sys.stdin.readline()
        sender_id = os.urandom(8)
        c0, t0 = cpu_s(), time.time()
        for seq in range(frames):
            pub.send(framing.encode(msg, sender_id, seq, t0, b""))
        t1 = time.time()
        pub.close(linger=10_000)
        ctx.term()
    print(json.dumps({"start": t0, "end": t1, "cpu": cpu_s() - c0}), flush=True)


# ---------------------------------------------------------------------- the driver
def one_run(channel: str, n_rx: int, frames: int, mode: str) -> dict:
    from bus_sim.zmqbus import Broker

    me = [sys.executable, os.path.abspath(__file__)]
    with Broker(channel) as broker:
        rxs = [
            subprocess.Popen([*me, "--role", "receiver", "--channel", channel, "--frames",
                              str(frames), "--mode", mode], stdout=subprocess.PIPE, text=True)
            for _ in range(n_rx)
        ]  # fmt: skip
        for p in rxs:
            assert p.stdout.readline().strip() == "ready"
        tx = subprocess.Popen([*me, "--role", "sender", "--channel", channel, "--frames",
                               str(frames), "--mode", mode],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)  # fmt: skip
        assert tx.stdout.readline().strip() == "ready"
        p0 = sum(thread_cpu_s(t) for t in broker.thread_ids)
        tx.stdin.write("go\n")
        tx.stdin.flush()
        sent = json.loads(tx.stdout.readline())
        recvd = [json.loads(p.stdout.readline()) for p in rxs]
        proxy_cpu = sum(thread_cpu_s(t) for t in broker.thread_ids) - p0
        stats = broker.statistics()
        for p in [tx, *rxs]:
            p.wait(30)
    span = max(r["last"] for r in recvd) - sent["start"]
    got = sum(r["got"] for r in recvd)
    return {
        "mode": mode,
        "receivers": n_rx,
        "frames": frames,
        "send_rate": frames / (sent["end"] - sent["start"]),
        "span_s": span,
        "delivered": got,
        "aggregate_rate": got / span,
        "per_receiver_rate": min(r["got"] / (r["last"] - sent["start"]) for r in recvd),
        "missing": n_rx * frames - got,
        "lost_seq": sum(r["lost"] for r in recvd),
        "cpu_sender_s": sent["cpu"],
        "cpu_receivers_s": sum(r["cpu"] for r in recvd),
        "cpu_proxy_s": proxy_cpu,
        "proxy_msgs_in": stats["frontend_msgs_in"],
    }


def show(r: dict) -> None:
    print(
        f"{r['mode']:>4} 1->{r['receivers']:<2}: sent {r['frames']} at {r['send_rate']:,.0f} frames/s; "
        f"delivered {r['delivered']} in {r['span_s']:.2f} s = {r['aggregate_rate']:,.0f} frames/s "
        f"aggregate ({r['per_receiver_rate']:,.0f} per receiver); missing {r['missing']}, "
        f"lost (sequence gaps) {r['lost_seq']}"
    )
    per_frame_rx = 1e6 * r["cpu_receivers_s"] / max(r["delivered"], 1)
    per_frame_tx = 1e6 * r["cpu_sender_s"] / r["frames"]
    per_frame_px = 1e6 * r["cpu_proxy_s"] / r["frames"]
    print(
        f"          CPU: sender {r['cpu_sender_s']:.2f} s ({per_frame_tx:.1f} us/frame), "
        f"receivers {r['cpu_receivers_s']:.2f} s ({per_frame_rx:.1f} us/frame delivered), "
        f"proxy {r['cpu_proxy_s']:.2f} s ({per_frame_px:.1f} us/frame in)",
        flush=True,
    )
    total = r["cpu_sender_s"] + r["cpu_receivers_s"] + r["cpu_proxy_s"]
    print(
        f"          per CPU second of the whole chain: {r['delivered'] / max(total, 1e-9):,.0f} "
        f"frames delivered (the wall rate above is this machine's share of its cores)",
        flush=True,
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200_000, help="frames per run")
    ap.add_argument("--fanout", type=int, default=12, help="receivers of the fan-out run")
    ap.add_argument("--mode", choices=("bus", "raw", "both"), default="both")
    ap.add_argument("--tcp", action="store_true", help="tcp://127.0.0.1 instead of ipc://")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    ap.add_argument("--role", choices=("sender", "receiver"), help=argparse.SUPPRESS)
    ap.add_argument("--channel", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "sender":
        sender(args.channel, args.frames, args.mode)
        return 0
    if args.role == "receiver":
        receiver(args.channel, args.frames, args.mode)
        return 0
    modes = ("raw", "bus") if args.mode == "both" else (args.mode,)
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"zmq transport: {args.frames} frames per run, {os.cpu_count()} CPUs (load average "
          f"{load}), {'tcp://127.0.0.1' if args.tcp else 'ipc://'}", flush=True)  # fmt: skip
    results = []
    with tempfile.TemporaryDirectory(prefix="bench-zmq-") as tmp:
        for mode in modes:
            for n_rx in (1, args.fanout):
                if args.tcp:
                    with socket.socket() as s:
                        s.bind(("127.0.0.1", 0))
                        port = s.getsockname()[1]
                    channel = f"tcp://127.0.0.1:{port}"
                else:
                    channel = f"ipc://{tmp}/{mode}{n_rx}"
                r = one_run(channel, n_rx, args.frames, mode)
                show(r)
                results.append(r)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(results, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
