"""Frames per second through the simulated CAN bus against python-can's virtual bus, and the
cost of a frame's wire time against ``bus_sim/busload.py``'s exact count, in one run.

    python bench/bench_simbus.py [--frames N] [--nodes 127] [--repeat R]

Throughput: one sender and ``--nodes`` receivers, each with acceptance filters as a BMS node
has them (Sync 0x080, its own Meas 0x200+n and its two ring neighbours' Est 0x180+n+-1).
The sender sends N frames cycling through Sync, every Est and every Meas; the time includes
draining every receiver. ``simbus``: free-running shared medium, receivers consume with
``recv(0)``; ``simbus lockstep``: a private medium at 1 Mbit/s, one ``run_until`` per round of
frames; ``simbus listeners``: lockstep, delivery to listener callbacks (no queues);
``virtual``: python-can's virtual bus, the same filters (applied in ``recv``, after every
frame was copied into every receiver's queue). Best of R repeats; ratios from this run.

Wire time: CPU microseconds per frame for random 8-byte frames of our identifiers: the
table-driven count (``bitcount.classic_bits``), the medium's cached path on a miss and on a hit,
and ``busload.exact_frame_bits`` (bit by bit). Both counts are checked equal.

Load: the nodes' codec-encoded traffic of ``--ticks`` 100 ms ticks on one lockstep channel
(the master's Meas and Sync in send order, each node's Est and Cmd, Diag and Heartbeat at 1 s) at
250 k, 500 k and 1 Mbit/s: mean and worst load per tick, late frames, max lateness.
"""

from __future__ import annotations

import argparse
import random
import time
import timeit

import can

from bus_sim import busload
from bus_sim.simbus import BitCache, Medium, SimBus, classic_bits


def node_filters(n: int, nodes: int) -> list[dict]:
    left = (n - 2) % nodes + 1
    right = n % nodes + 1
    ids = (0x80, 0x200 + n, 0x180 + left, 0x180 + right)
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]


def traffic(nodes: int, frames: int) -> list[can.Message]:
    ids = (
        [0x80] + [0x180 + n for n in range(1, nodes + 1)] + [0x200 + n for n in range(1, nodes + 1)]
    )
    rng = random.Random(1)
    return [
        can.Message(
            arbitration_id=ids[k % len(ids)],
            is_extended_id=False,
            data=bytes(rng.randrange(256) for _ in range(8)),
        )
        for k in range(frames)
    ]


def drain(buses) -> int:
    got = 0
    for b in buses:
        while b.recv(0) is not None:
            got += 1
    return got


def drain_virtual(buses) -> int:
    """recv(0) returns None on a frame its filters reject, so loop on the queue itself."""
    got = 0
    for b in buses:
        while not b.queue.empty():
            if b.recv(0) is not None:
                got += 1
    return got


def run_virtual(msgs, nodes: int) -> tuple[float, int]:
    channel = f"bench-virtual-{time.monotonic_ns()}"
    tx = can.Bus(interface="virtual", channel=channel)
    rx = [
        can.Bus(interface="virtual", channel=channel, can_filters=node_filters(n, nodes))
        for n in range(1, nodes + 1)
    ]
    try:
        t0 = time.process_time()
        for m in msgs:
            tx.send(m)
        got = drain_virtual(rx)
        return time.process_time() - t0, got
    finally:
        for b in (tx, *rx):
            b.shutdown()


def run_simbus_free(msgs, nodes: int) -> tuple[float, int]:
    channel = f"bench-simbus-{time.monotonic_ns()}"
    tx = can.Bus(interface="simbus", channel=channel, bitrate=1_000_000)
    rx = [
        can.Bus(interface="simbus", channel=channel, can_filters=node_filters(n, nodes))
        for n in range(1, nodes + 1)
    ]
    try:
        t0 = time.process_time()
        for m in msgs:
            tx.send(m)
        got = drain(rx)
        return time.process_time() - t0, got
    finally:
        for b in (tx, *rx):
            b.shutdown()


def run_simbus_lockstep(msgs, nodes: int, listeners: bool) -> tuple[float, int]:
    medium = Medium("bench", bitrate=1_000_000)
    tx = SimBus("bench", medium=medium)
    count = [0]

    def on_frame(msg) -> None:
        count[0] += 1

    rx = [
        SimBus(
            "bench",
            medium=medium,
            can_filters=node_filters(n, nodes),
            listener=on_frame if listeners else None,
        )
        for n in range(1, nodes + 1)
    ]
    round_len = 1 + 2 * nodes
    try:
        t0 = time.process_time()
        for start in range(0, len(msgs), round_len):
            for m in msgs[start : start + round_len]:
                tx.send(m)
            medium.run_for(1.0)  # budget far above the round's wire time: nothing late
        got = count[0] if listeners else drain(rx)
        elapsed = time.process_time() - t0
        assert medium.stats.late_frames == 0
        return elapsed, got
    finally:
        for b in (tx, *rx):
            b.shutdown()


def best(fn, repeat: int) -> tuple[float, int]:
    runs = [fn() for _ in range(repeat)]
    got = {g for _, g in runs}
    assert len(got) == 1, got
    return min(t for t, _ in runs), got.pop()


def wire_cost(number: int, repeat: int) -> dict[str, float]:
    rng = random.Random(2)
    frames = [
        (
            rng.choice([0x80, 0x181, 0x1FF, 0x201, 0x27F, 0x701]),
            bytes(rng.randrange(256) for _ in range(8)),
        )
        for _ in range(number)
    ]
    for fid, data in frames[:2000]:
        assert classic_bits(fid, False, False, 8, data) == busload.exact_frame_bits(fid, data)
    msgs = [can.Message(arbitration_id=f, is_extended_id=False, data=d) for f, d in frames]

    def table():
        for fid, data in frames:
            classic_bits(fid, False, False, 8, data)

    def exact():
        for fid, data in frames:
            busload.exact_frame_bits(fid, data)

    def cached_miss():
        cache = BitCache(size=len(msgs) + 1)
        for m in msgs:
            cache.bits(m)

    hot = BitCache()
    for m in msgs:
        hot.bits(m)

    def cached_hit():
        for m in msgs:
            hot.bits(m)

    out = {}
    for name, fn in (
        ("table-driven (bitcount.classic_bits)", table),
        ("medium cache, miss (message in)", cached_miss),
        ("medium cache, hit", cached_hit),
        ("busload.exact_frame_bits", exact),
    ):
        out[name] = (
            min(timeit.repeat(fn, number=1, repeat=repeat, timer=time.process_time)) / number * 1e6
        )
    return out


def tick_frames(nodes: int, tick: int) -> tuple[list[can.Message], list[can.Message]]:
    """One tick's frames as the simulator and the nodes offer them (codec-encoded): the
    master's Meas per node and Sync; per node Est and Cmd, and a Heartbeat every tenth tick
    (staggered by node-ID, the DBC's 1000 ms against the 100 ms tick)."""
    from dbc.codec import Mode, NodeState, get_codec

    codec = get_codec()
    rng = random.Random(tick)
    master = [
        codec.encode("Meas", n, {"SoC": rng.uniform(0.2, 0.9), "Load": rng.uniform(0, 0.2)}, tick)
        for n in range(1, nodes + 1)
    ]
    master.append(codec.encode("Sync", None, {"Tick": tick, "PeriodMs": 10_000}))
    node = []
    for n in range(1, nodes + 1):
        node.append(
            codec.encode(
                "Est",
                n,
                {"PowerEstimate": rng.uniform(0, 0.2), "SocEstimate": rng.uniform(0.2, 0.9)},
                tick,
            )
        )
        node.append(
            codec.encode(
                "Cmd", n, {"PowerSetpoint": rng.uniform(-1, 1), "Mode": Mode.Discharge}, tick
            )
        )
        if (tick + n) % 10 == 0:
            diag = {
                "MaxXiPower": 0.5,
                "MaxXiSoc": 0.5,
                "FunnelViolations": 0,
                "DroppedFrames": 0,
                "Neighbours": 2,
            }
            node.append(codec.encode("Diag", n, diag, tick // 10))
            node.append(codec.encode("Heartbeat", n, {"NodeState": NodeState.Operational}))
    return master, node


def overload_table(nodes: int, ticks: int, cycle_s: float) -> None:
    """Load per tick, late frames and lateness of the nodes' traffic at each bitrate."""
    import warnings

    from bus_sim.simbus import SimBusOverloadWarning

    print(
        f"{nodes} nodes, one channel, {cycle_s * 1e3:.0f} ms tick, {ticks} ticks (exact stuffing)"
    )
    print(f"{'bit/s':>9} {'load mean':>10} {'worst':>7} {'late frames':>12} {'max late ms':>12}")
    frames = [tick_frames(nodes, k) for k in range(ticks)]
    for bitrate in busload.BITRATES[1:]:
        medium = Medium("load", bitrate=bitrate)
        master = SimBus("load", medium=medium, tx_fifo=True)
        node_bus = SimBus("load", medium=medium)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", SimBusOverloadWarning)
                for k, (m_frames, n_frames) in enumerate(frames):
                    for m in m_frames:
                        master.send(m)
                    for m in n_frames:
                        node_bus.send(m)
                    medium.run_until((k + 1) * cycle_s)
            st = medium.stats
            print(
                f"{bitrate:>9} {st.load_mean:>10.1%} {st.load_worst:>7.1%} "
                f"{st.late_frames:>12} {st.max_lateness_s * 1e3:>12.2f}"
            )
        finally:
            master.shutdown()
            node_bus.shutdown()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=5000)
    parser.add_argument("--nodes", type=int, default=127)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--wire-frames", type=int, default=20_000)
    parser.add_argument("--ticks", type=int, default=30)
    args = parser.parse_args()

    msgs = traffic(args.nodes, args.frames)
    print(f"throughput: 1 sender, {args.nodes} filtered receivers, {args.frames} frames")
    rows = [
        ("virtual (python-can)", best(lambda: run_virtual(msgs, args.nodes), 1)),
        (
            "simbus (free-running, recv)",
            best(lambda: run_simbus_free(msgs, args.nodes), args.repeat),
        ),
        (
            "simbus lockstep (recv)",
            best(lambda: run_simbus_lockstep(msgs, args.nodes, False), args.repeat),
        ),
        (
            "simbus lockstep (listeners)",
            best(lambda: run_simbus_lockstep(msgs, args.nodes, True), args.repeat),
        ),
    ]
    deliveries = {got for _, (_, got) in rows}
    assert len(deliveries) == 1, f"the buses delivered different frame counts: {deliveries}"
    base = rows[0][1][0]
    print(f"{'bus':<30} {'frames/s':>10} {'us/frame':>9} {'x virtual':>10}")
    for name, (elapsed, _got) in rows:
        print(
            f"{name:<30} {args.frames / elapsed:>10,.0f} {elapsed / args.frames * 1e6:>9.1f} "
            f"{base / elapsed:>10.1f}"
        )
    print(f"(every bus delivered the same {deliveries.pop()} filtered frames)")
    print()
    print(f"wire time of one 8-byte frame, {args.wire_frames} random frames")
    cost = wire_cost(args.wire_frames, args.repeat)
    exact = cost["busload.exact_frame_bits"]
    print(f"{'method':<36} {'us/frame':>9} {'x faster':>9}")
    for name, us in cost.items():
        print(f"{name:<36} {us:>9.2f} {exact / us:>9.1f}")
    print()
    overload_table(args.nodes, args.ticks, 0.1)


if __name__ == "__main__":
    main()
