"""Benchmark: the DC network's cost per tick at 12 and 127 buses, against the same plant without it.

``python bench/bench_network.py [n ...] [--ticks T] [--substeps S]`` builds, per node count, the
scenario of ``bench/bench_kernel.py`` (node IDs 1..n, the paper's gains, sinusoidal loads) on
case1_battery's Thevenin packs (hil_scenarios/case1_battery.toml, ``S`` sub-steps per tick)
and on the ideal plant, each once without a ``[network]`` and once on a DC network: 380 V,
a radial feeder 1-2-...-n of 0.308 Ohm sections (case4_network's feeder cable), droop 0.05 V/W,
constant-power loads. It measures what the tick engine asks of its plant every tick
(:class:`bus_sim.core.plantrun.PlantRun`): the ground truth's output (of a physical plant or
a network; none for the plain ideal plant) and the advance over the tick in the model's own
sub-steps, set-points held (0.06 +- 0.01/h, random per node). No bus, no log, no node: the
plant only. Median CPU time per tick over ``T`` ticks (of the running thread), both runs of a
model in the same process; the ratio is from them. The network's own cost per power flow is
(network - plain) / (sub-steps + 1) (one flow per sub-step and one for the truth). Figures,
not assertions.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_kernel import scenario_text  # noqa: E402
from bench_plant import battery_plant  # noqa: E402

from bus_sim.core.plantguard import PlantGuard  # noqa: E402
from bus_sim.core.plantrun import PlantRun  # noqa: E402
from hil_scenarios.loader import loads_scenario  # noqa: E402

COUNTS = (12, 127)


def network_table(n: int, base_w: float | None) -> str:
    """A ``[network]`` of ``n`` buses on one radial feeder (module docstring)."""
    base = "" if base_w is None else f"power_base_w = {base_w}\n"
    lines = "".join(
        f"[[network.lines]]\nfrom = {i}\nto = {i + 1}\nr_ohm = 0.308\n" for i in range(1, n)
    )
    return f"\n[network]\nv_nom = 380.0\ndroop_v_per_w = 0.05\n{base}{lines}"


def per_tick(scenario, ticks: int) -> tuple[float, float]:
    """(median CPU seconds per tick of the plant's work, Newton iterations per flow)."""
    plant = PlantRun(scenario, PlantGuard(scenario, lambda *a, **k: None))
    dt = scenario.timing.period_h
    rng = np.random.default_rng(1)
    power = 0.06 + 0.01 * rng.standard_normal(scenario.n)
    times = []
    clock = time.thread_time
    looks = plant.physical or plant.network is not None
    for k in range(ticks):
        t0 = clock()
        if looks:
            plant.output(k * dt, power)
        plant.advance(power, dt, k * dt)
        times.append(clock() - t0)
    its = 0.0
    if plant.network is not None:
        s = plant.network.stats
        its = s.iterations / max(s.substeps, 1)
    return float(np.median(times)), its


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("counts", nargs="*", type=int, default=list(COUNTS))
    ap.add_argument("--ticks", type=int, default=1000)
    ap.add_argument("--substeps", type=int, default=10, help="Thevenin sub-steps per tick")
    args = ap.parse_args(argv)
    print(f"plant cost per tick with and without the DC network (median CPU time over "
          f"{args.ticks} ticks; Thevenin: {args.substeps} sub-steps per tick)")  # fmt: skip
    print(f"{'plant':>9} {'buses':>6} {'plain us':>10} {'network us':>11} {'ratio':>7} "
          f"{'us/flow':>8} {'newton/flow':>12}")  # fmt: skip
    for n in args.counts:
        text = scenario_text(n, hours=1.0)
        for label, plant, subs, base_w in (
            ("thevenin", battery_plant(args.substeps), args.substeps, None),
            ("ideal", "", 1, 5180.0),
        ):
            plain = loads_scenario(text + plant, source=f"bench{n}.toml")
            net = loads_scenario(text + plant + network_table(n, base_w), source=f"bench{n}.toml")
            t_plain, _ = per_tick(plain, args.ticks)
            t_net, its = per_tick(net, args.ticks)
            flow = (t_net - t_plain) / (subs + 1)
            print(
                f"{label:>9} {n:>6} {t_plain * 1e6:>10.1f} {t_net * 1e6:>11.1f} "
                f"{t_net / t_plain:>7.1f} {flow * 1e6:>8.1f} {its:>12.2f}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
