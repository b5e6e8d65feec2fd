"""Benchmark: the plant's own cost per tick at 12 and 127 nodes, ideal against Thevenin.

``python bench/bench_plant.py [n ...] [--ticks T] [--substeps S]`` builds, per node count, the
scenario of ``bench/bench_kernel.py`` (node IDs 1..n, the paper's gains, sinusoidal loads) once
with the ideal plant (the default) and once with case1_battery's Thevenin packs
(hil_scenarios/case1_battery.toml: 14 cells of the ecm_example set, one RC branch, a converter
lag and ramp), and measures, for each, what the tick engine asks of its plant every tick
(:class:`bus_sim.core.plantrun.PlantRun`): the ground truth's output of a physical plant
(:meth:`PlantRun.output`, none for the ideal one) and the advance over the tick in the model's
own sub-steps, set-points held, the guard's onset bookkeeping included. No bus, no log, no
node: the plant only. Median CPU time per tick over ``T`` ticks (of the running thread), both
models in the same run; the ratio is from it. Figures, not assertions.
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_kernel import scenario_text  # noqa: E402

from bus_sim.core.plantguard import PlantGuard  # noqa: E402
from bus_sim.core.plantrun import PlantRun  # noqa: E402
from hil_scenarios import shipped  # noqa: E402
from hil_scenarios.loader import loads_scenario  # noqa: E402

COUNTS = (12, 127)


def battery_plant(substeps: int) -> str:
    """case1_battery's ``[plant]`` tables, with ``substeps`` sub-steps per tick."""
    text = shipped("case1_battery").read_text()
    plant = text[text.index("[plant]") : text.index("[estimator]")]
    return "\n" + re.sub(r"substeps = \d+", f"substeps = {substeps}", plant)


def per_tick(scenario, ticks: int) -> float:
    """Median CPU seconds per tick of the plant's work in the engine (module docstring)."""
    plant = PlantRun(scenario, PlantGuard(scenario, lambda *a, **k: None))
    dt = scenario.timing.period_h
    rng = np.random.default_rng(1)
    power = 0.06 + 0.01 * rng.standard_normal(scenario.n)
    times = []
    clock = time.thread_time
    for k in range(ticks):
        t0 = clock()
        if plant.physical:
            plant.output(k * dt, power)
        plant.advance(power, dt, k * dt)
        times.append(clock() - t0)
    return float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("counts", nargs="*", type=int, default=list(COUNTS))
    ap.add_argument("--ticks", type=int, default=2000)
    ap.add_argument("--substeps", type=int, default=10, help="Thevenin sub-steps per tick")
    args = ap.parse_args(argv)
    print(f"plant cost per tick (median CPU time over {args.ticks} ticks; Thevenin: "
          f"{args.substeps} sub-steps per tick)")  # fmt: skip
    print(f"{'nodes':>6} {'ideal us':>10} {'thevenin us':>12} {'ratio':>7} {'us/sub-step':>12}")
    for n in args.counts:
        base = scenario_text(n, hours=1.0)
        ideal = loads_scenario(base, source=f"bench{n}.toml")
        battery = loads_scenario(base + battery_plant(args.substeps), source=f"bench{n}.toml")
        t_ideal = per_tick(ideal, args.ticks)
        t_batt = per_tick(battery, args.ticks)
        print(
            f"{n:>6} {t_ideal * 1e6:>10.1f} {t_batt * 1e6:>12.1f} {t_batt / t_ideal:>7.1f} "
            f"{t_batt / args.substeps * 1e6:>12.1f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
