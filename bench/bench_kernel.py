"""Benchmark: the nodes' per-tick cost at 12, 32, 64 and 127 nodes, three ways of running them.

``python bench/bench_kernel.py [n ...] [--ticks T]`` builds, per node count, a scenario with node
IDs 1..n on a random connected graph (mean degree about 5.6), the paper's gains and sinusoidal
loads, and measures in lockstep with ideal delivery (:mod:`bus_sim.runners.ideal`: one thread, each
frame handed only to the nodes that listen to it, no bus, no log):

* ``BmsNode x n``  one :class:`bms_node.node.BmsNode` per node (the kernel as a batch of one),
* ``NodeGroup``    one :class:`bms_node.group.NodeGroup` (the kernel once per tick for all),

the median CPU time (of the running thread: less sensitive than wall time to other work on a
shared machine) of the nodes' whole work per tick (E2E checks, integration, allocation,
encoding), and the reference runner's fixed-step mode (:func:`bus_sim.reference.runner.simulate`,
the same kernel over the whole network, no frames) per tick, best of three runs (the whole
simulation, plant and allocation included). Ratios are from the same run; the NodeGroup's
median wall time per tick is printed too.
Figures, not assertions.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

from bus_sim.reference.runner import simulate
from bus_sim.runners.ideal import run_ideal
from hil_scenarios import shipped
from hil_scenarios.loader import loads_scenario

COUNTS = (12, 32, 64, 127)


def scenario_text(n: int, hours: float, seed: int = 1) -> str:
    """A Case 1-like scenario of ``n`` nodes (ids 1..n) on a random connected graph."""
    case1 = shipped("case1").read_text()
    estimator = case1[case1.index("[estimator]") : case1.index("[graph]")]
    p = min(1.0, 3.6 / max(n - 1, 1))  # tree (mean degree ~2) + p (n - 1): about 5.6
    lines = [
        f'name = "bench{n}"',
        "a1 = 0.9",
        "a2 = 0.1",
        "[timing]",
        f"duration_h = {hours}",
        "period_s = 10.0",
        "substeps = 20",
        "bitrate = 500000",
        "silence_ticks = 3",
        estimator.strip(),
        "[graph]",
        'kind = "random"',
        f"p = {p:.6f}",
        f"seed = {seed}",
    ]
    for i in range(1, n + 1):
        lines += [
            "[[nodes]]",
            f"id = {i}",
            f"soc0 = {0.5 + 0.3 * ((i * 37) % n) / n:.4f}",
            f'load = {{ kind = "sine", offset = {0.05 + 0.02 * ((i * 11) % n) / n:.4f}, '
            f"amplitude = 0.01, omega = 1.0, phase = {i % 7}.0 }}",
        ]
    return "\n".join(lines) + "\n"


def bench(n: int, ticks: int) -> dict[str, float]:
    hours = ticks * 10.0 / 3600.0
    scenario = loads_scenario(scenario_text(n, round(hours, 6)), source=f"bench{n}.toml")
    degree = 2 * len(scenario.edges) / n
    single = run_ideal(scenario, "single", ticks=ticks)
    group = run_ideal(scenario, "group", ticks=ticks)
    ref_ms = math.inf
    for _ in range(3):  # the best of three: the machine may be busy with other work
        started = time.thread_time()
        trace = simulate(scenario, "fixed")
        ref_ms = min(ref_ms, 1e3 * (time.thread_time() - started) / trace.t.size)
    return {
        "n": n,
        "degree": degree,
        "single": single.node_cpu_ms_median,
        "group": group.node_cpu_ms_median,
        "group_wall": group.node_ms_median,
        "reference": ref_ms,
    }


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="bench_kernel", description=__doc__.splitlines()[0])
    parser.add_argument("counts", nargs="*", type=int, default=list(COUNTS))
    parser.add_argument("--ticks", type=int, default=60, help="ticks per run (default 60)")
    args = parser.parse_args(argv)
    rows = [bench(n, args.ticks) for n in args.counts]
    print(
        f"node math per tick (median CPU ms), lockstep with ideal delivery, {args.ticks} ticks, "
        "20 sub-steps"
    )
    print(
        f"{'nodes':>5} {'degree':>6} | {'BmsNode x n':>11} {'NodeGroup':>10} {'reference':>10}"
        f" | {'single/group':>12} {'group/ref':>9} | {'group wall':>10}"
    )
    for r in rows:
        print(
            f"{r['n']:5d} {r['degree']:6.1f} | {r['single']:8.2f} ms {r['group']:7.2f} ms"
            f" {r['reference']:7.2f} ms | {r['single'] / r['group']:11.1f}x"
            f" {r['group'] / r['reference']:8.1f}x | {r['group_wall']:7.2f} ms"
        )
    if len(rows) > 1:
        lo, hi = rows[0], rows[-1]
        print(
            f"{hi['n']} vs {lo['n']} nodes: BmsNode x n {hi['single'] / lo['single']:.1f}x, "
            f"NodeGroup {hi['group'] / lo['group']:.1f}x, reference "
            f"{hi['reference'] / lo['reference']:.1f}x"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
