"""Benchmark: the CPU one ``bess-hil node`` process spends per tick, and where it goes.

A Case 4 node (``--scenario case4``, ``--node 3``: 20 sub-steps, both channels, three
neighbours) is fed, over a ZeroMQ proxy on a private ipc:// endpoint, exactly the frames it gets
in a run: per tick its ``Meas(k)`` and ``Sync(k)``, then its neighbours' ``Est(k)`` (and their
``Heartbeat`` every 10 ticks), recorded first from an in-process lockstep run
(:func:`bus_sim.runners.ideal.run_ideal`). The feeder plays tick after tick in lockstep (the next
tick once the node's ``Cmd`` is in) and checks that the node's answers are those of the
in-process run, byte for byte.

1. **Node process**: a real ``bess-hil node`` process per configuration; its CPU per tick is
   the process's CPU time (utime + stime from /proc/<pid>/stat, all its threads) between tick
   ``--warmup`` and the last, divided by the ticks: robust to other load on the machine. Split
   by thread (/proc/<pid>/task): the node's agent, ZeroMQ's I/O threads, the rest (the
   life-cycle loop). Configurations: ``--step scalar`` (the lone node's step, the default) and
   ``--step kernel`` (the batched kernel as a batch of one) of this tree, and with
   ``--baseline DIR`` a node of another source tree (e.g. ``git archive`` of an older commit,
   run with ``PYTHONPATH=DIR``).
2. **Breakdown** (in this process, the same frames, the node's bus as a node process opens it):
   CPU time of this thread (``time.thread_time``) per tick in receive (``bus.recv`` through the
   fault layer and the zmq bus), decode and checks (:meth:`BmsNode.take`), estimator step
   (liveness, integration, estimate), answer (allocation, encoding) and send (``bus.send``);
   ZeroMQ's I/O thread is not in it (see 1).

Figures, not assertions. ::

    python bench/bench_node_tick.py [--ticks 3000] [--repeat 3] [--baseline /tmp/base]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import can

import bus_sim.runners.ideal as ideal
from bms_node.node import BmsNode, NodeConfig
from bus_sim.core.bootup import run_end_frame
from bus_sim.core.faultbus import FaultBus, NodeFaultLayer
from bus_sim.zmqbus import Broker
from bus_sim.zmqbus.subscriptions import NMT_ID, exact_filters
from dbc.codec import get_codec
from dbc.nmt import NmtCommand, nmt_frame
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario

CLK_TCK = os.sysconf("SC_CLK_TCK")
PHASES = ("receive", "decode+checks", "estimator step", "answer (alloc+encode)", "send")


@dataclass
class Recording:
    """Per tick what node ``nid`` receives (plant frames, then its neighbours' answers) and
    what it answers, from an in-process lockstep run."""

    nid: int
    plant: list[list[can.Message]] = field(default_factory=list)
    heard: list[list[can.Message]] = field(default_factory=list)
    answers: list[list[tuple[int, bytes]]] = field(default_factory=list)


def record(scenario, nid: int, ticks: int) -> Recording:
    """The frames of ``ticks`` ticks of an in-process lockstep run, as node ``nid`` sees them."""
    listen = BmsNode(NodeConfig.from_scenario(scenario, nid)).listen_ids
    rec = Recording(nid)
    plant_frames = ideal.plant_frames

    def tap(*args, **kwargs):
        frames = plant_frames(*args, **kwargs)
        rec.plant.append([m for m in frames if m.arbitration_id in listen])
        return frames

    def on_tick(k: int, answers: dict[int, list[can.Message]]) -> None:
        heard = [m for j, fr in answers.items() if j != nid for m in fr]
        heard = [m for m in heard if m.arbitration_id in listen]
        rec.heard.append(sorted(heard, key=lambda m: m.arbitration_id))
        rec.answers.append([(m.arbitration_id, bytes(m.data)) for m in answers.get(nid, ())])

    ideal.plant_frames = tap  # type: ignore[assignment]
    try:
        ideal.run_ideal(scenario, ticks=ticks, on_tick=on_tick)
    finally:
        ideal.plant_frames = plant_frames
    return rec


def proc_cpu(pid: int) -> dict[str, float]:
    """CPU seconds (utime + stime) per thread of ``pid``, keyed ``name:tid``."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/stat", encoding="ascii") as fh:
                stat = fh.read()
        except OSError:
            continue
        name = stat[stat.index("(") + 1 : stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2 :].split()
        out[f"{name}:{tid}"] = (int(fields[11]) + int(fields[12])) / CLK_TCK
    return out


def thread_class(key: str, agent_tid: str | None) -> str:
    name, tid = key.rsplit(":", 1)
    if name.startswith("ZMQbg"):
        return "zmq I/O"
    if tid == agent_tid:
        return "node agent"
    return "other"


def play_process(
    rec: Recording, scenario_path: Path, channel: str, warmup: int, step: str | None, tree: str
) -> dict:
    """One ``bess-hil node`` process fed the recording; its CPU per tick, split by thread."""
    nid = rec.nid
    codec = get_codec()
    cmd_id = codec.frame_id("Cmd", nid)
    feeder = can.Bus(interface="zmq", channel=channel)
    feeder.set_filters([{"can_id": cmd_id, "can_mask": 0x7FF}] + [
        {"can_id": codec.frame_id(k, nid), "can_mask": 0x7FF} for k in ("Est", "Diag", "Heartbeat")
    ])  # fmt: skip
    env = dict(os.environ)
    cmd = [sys.executable, "-m", "bus_sim", "node", str(scenario_path), "--node-id", str(nid)]
    cmd += ["-i", "zmq", "-c", channel]
    if step is not None:
        cmd += ["--step", step]
    if tree:
        env["PYTHONPATH"] = tree
    proc = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True, cwd=tree or None)
    mismatches = 0
    try:
        deadline = time.monotonic() + 60
        while True:  # its boot-up heartbeat
            msg = feeder.recv(1.0)
            if msg is not None and msg.arbitration_id == codec.frame_id("Heartbeat", nid):
                break
            if time.monotonic() > deadline or proc.poll() is not None:
                raise SystemExit(f"node process gave no boot-up: {proc.stderr.read()}")
        feeder.send(nmt_frame(NmtCommand.START, nid))
        samples: dict[int, tuple[float, dict[str, float]]] = {}
        n = len(rec.plant)
        for k in range(n):
            if k in (warmup, n - 1):
                samples[k] = (time.monotonic(), proc_cpu(proc.pid))
            for m in rec.plant[k]:
                feeder.send(m)
            got: list[tuple[int, bytes]] = []
            while True:
                msg = feeder.recv(10.0)
                if msg is None:
                    raise SystemExit(f"tick {k}: no Cmd from the node")
                if msg.arbitration_id == codec.frame_id("Heartbeat", nid) and msg.data[0] != 5:
                    continue  # pre-operational heartbeats before the start took effect
                got.append((msg.arbitration_id, bytes(msg.data)))
                if msg.arbitration_id == cmd_id:
                    break
            if got != rec.answers[k]:
                mismatches += 1
            for m in rec.heard[k]:
                feeder.send(m)
        feeder.send(run_end_frame(n - 1, 0))
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        feeder.shutdown()
    (w0, c0), (w1, c1) = samples[warmup], samples[n - 1]
    ticks = n - 1 - warmup
    spent = {k: c1.get(k, 0.0) - c0.get(k, 0.0) for k in c1}
    # the agent: the thread that spent the most besides ZeroMQ's
    others = {k: v for k, v in spent.items() if not k.startswith("ZMQbg")}
    agent = max(others, key=others.get).rsplit(":", 1)[1] if others else None
    split: dict[str, float] = {}
    for key, value in spent.items():
        cls = thread_class(key, agent)
        split[cls] = split.get(cls, 0.0) + value
    return {
        "cpu_ms": 1e3 * sum(spent.values()) / ticks,
        "split_ms": {k: 1e3 * v / ticks for k, v in split.items()},
        "wall_ms": 1e3 * (w1 - w0) / ticks,
        "mismatched_ticks": mismatches,
    }


def breakdown(rec: Recording, scenario, channel: str, warmup: int, step: str | None) -> dict:
    """Per-phase CPU time (this thread) of a node fed the recording in this process."""
    nid = rec.nid
    feeder = can.Bus(interface="zmq", channel=channel)
    raw = can.Bus(interface="zmq", channel=channel)
    cfg = NodeConfig.from_scenario(scenario, nid)
    if step is not None:
        cfg.step = step
    node = BmsNode(cfg)
    raw.set_filters(exact_filters(node.listen_ids | {NMT_ID}))
    bus = FaultBus(raw, NodeFaultLayer(scenario, nid))
    spent = dict.fromkeys(PHASES, 0.0)
    clock = time.thread_time
    mismatches = 0
    try:
        for k in range(len(rec.plant)):
            if k == warmup:
                spent = dict.fromkeys(PHASES, 0.0)
            frames = rec.plant[k] + rec.heard[k]
            for m in frames:
                feeder.send(m)
            got = []
            for _ in frames:
                t0 = clock()
                msg = bus.recv(10.0)
                t1 = clock()
                spent["receive"] += t1 - t0
                assert msg is not None
                sync = node.take(msg)
                t2 = clock()
                spent["decode+checks"] += t2 - t1
                if sync is None:
                    continue
                step_ = node.begin_sync(*sync)
                if step_ is None:
                    continue
                node.integrate(step_)
                node.estimate(step_)
                t3 = clock()
                spent["estimator step"] += t3 - t2
                out = node.end_sync(step_, node.allocation())
                t4 = clock()
                spent["answer (alloc+encode)"] += t4 - t3
                for f in out:
                    bus.send(f)
                got = [(f.arbitration_id, bytes(f.data)) for f in out]
                spent["send"] += clock() - t4
            if got != rec.answers[k]:
                mismatches += 1
    finally:
        feeder.shutdown()
        bus.shutdown()
    ticks = len(rec.plant) - warmup
    result = {name: 1e3 * v / ticks for name, v in spent.items()}
    result["mismatched_ticks"] = mismatches
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="case4")
    parser.add_argument("--node", type=int, default=3)
    parser.add_argument("--ticks", type=int, default=3000)
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--repeat", type=int, default=3, help="runs per configuration")
    parser.add_argument("--baseline", metavar="DIR", help="also a node of this source tree")
    parser.add_argument("--no-breakdown", action="store_true")
    args = parser.parse_args(argv)
    scenario_path = shipped(args.scenario)
    scenario = load_scenario(scenario_path)
    node = BmsNode(NodeConfig.from_scenario(scenario, args.node))
    rec = record(scenario, args.node, args.ticks)
    frames = sum(len(a) + len(b) for a, b in zip(rec.plant, rec.heard)) / len(rec.plant)
    sent = sum(len(a) for a in rec.answers) / len(rec.answers)
    load = os.getloadavg()
    print(
        f"{args.scenario} node {args.node}: {len(node.neighbours)} neighbours, "
        f"{node.sub_power}/{node.sub_soc} sub-steps (power/soc), {frames:.2f} frames received "
        f"and {sent:.2f} sent per tick; {args.ticks} ticks ({args.warmup} warm-up), "
        f"{args.repeat} runs each; {os.cpu_count()} CPUs, load average "
        f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f}",
        flush=True,
    )
    configs: list[tuple[str, str | None, str]] = []
    if args.baseline:
        configs.append((f"baseline ({args.baseline})", None, str(Path(args.baseline).resolve())))
    configs += [("this tree, --step kernel", "kernel", ""), ("this tree, --step scalar", None, "")]
    with tempfile.TemporaryDirectory(prefix="bench-node-tick-") as tmp:
        with Broker(f"ipc://{tmp}/bus") as broker:
            print("\n== node process: CPU per tick (process CPU time / ticks), ms")
            for label, step, tree in configs:
                runs = [
                    play_process(rec, scenario_path, broker.channel, args.warmup, step, tree)
                    for _ in range(args.repeat)
                ]
                cpu = [r["cpu_ms"] for r in runs]
                parts = sorted({k for r in runs for k in r["split_ms"]})
                split = ", ".join(
                    f"{p} {statistics.median(r['split_ms'].get(p, 0.0) for r in runs):.3f}"
                    for p in parts
                )
                bad = sum(r["mismatched_ticks"] for r in runs)
                print(
                    f"{label:<44} {' / '.join(f'{c:.3f}' for c in cpu)} (median "
                    f"{statistics.median(cpu):.3f}; {split}); wall "
                    f"{statistics.median(r['wall_ms'] for r in runs):.3f} ms/tick; answers "
                    + ("identical to the in-process run" if not bad else f"DIFFER in {bad} ticks"),
                    flush=True,
                )
            if not args.no_breakdown:
                print("\n== breakdown in this process (this thread's CPU time per tick), ms")
                print(f"{'':<26}" + "".join(f"{p:>23}" for p in PHASES) + f"{'total':>9}")
                for label, step in (("--step kernel", "kernel"), ("--step scalar", "scalar")):
                    runs = [
                        breakdown(rec, scenario, broker.channel, args.warmup, step)
                        for _ in range(args.repeat)
                    ]
                    med = {p: statistics.median(r[p] for r in runs) for p in PHASES}
                    bad = sum(r["mismatched_ticks"] for r in runs)
                    print(
                        f"{label:<26}"
                        + "".join(f"{med[p]:>23.3f}" for p in PHASES)
                        + f"{sum(med.values()):>9.3f}"
                        + ("" if not bad else f"  answers DIFFER in {bad} ticks"),
                        flush=True,
                    )
    print(f"\nload average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
