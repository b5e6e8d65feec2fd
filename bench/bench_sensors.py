"""Benchmark: the sensor frames' cost per tick against the plant's own, and the bus load they add.

``python bench/bench_sensors.py [n ...] [--ticks T] [--repeats R]`` builds, per node count, the
scenario of ``bench/bench_kernel.py`` three times: with the ideal plant, with case1_battery's
Thevenin packs (bench/bench_plant.py), and with those packs and case1_battery's ``[sensors]``.
Per tick it measures, in the same run:

* **plant**: what the tick engine asks of its plant (bench_plant.per_tick: the ideal plant's
  advance; the Thevenin plant's output and advance in its sub-steps);
* **sense**: the simulator's side of the sensor frames: the sensors' measurement of every BESS
  (bus_sim/plant/sensors.py: noise, offset, faults, clipping) and the encoding of n Sense frames;
* **node**: the nodes' side: n Sense frames decoded, n estimator steps
  (bms_node/soc_estimator.py) and n Soc frames encoded.

CPU time of the running thread, the median per tick over ``T`` ticks, then the median over ``R``
repeats; the ratios are from those. Then the bus load the Sense and Soc frames add at
500 kbit/s (worst-case stuffing, the DBC's 100 ms tick; bus_sim/busload.py) for 4, 12 and 127
nodes, plain and in the classic SecOC layout. Figures, not assertions.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_kernel import scenario_text  # noqa: E402
from bench_plant import battery_plant, per_tick  # noqa: E402

from bms_node.soc_estimator import SocEstimator, SocEstimatorConfig  # noqa: E402
from bus_sim import busload  # noqa: E402
from bus_sim.plant.sensors import SensorSet  # noqa: E402
from dbc.codec import get_codec  # noqa: E402
from hil_scenarios import shipped  # noqa: E402
from hil_scenarios.loader import loads_scenario  # noqa: E402

COUNTS = (12, 127)
LOAD_COUNTS = (4, 12, 127)
BITRATE = 500_000


def sensors_table() -> str:
    """case1_battery's ``[sensors]`` table."""
    text = shipped("case1_battery").read_text()
    return text[text.index("\n[sensors]") : text.index("\n[estimator]")] + "\n"


def sense_per_tick(scenario, ticks: int) -> float:
    """Median CPU seconds per tick of the simulator's side: measure, then n Sense frames."""
    sensors = SensorSet(scenario)
    codec = get_codec()
    n = scenario.n
    rng = np.random.default_rng(2)
    volts, amps = 50.0 + rng.random(n), 6.0 + rng.random(n)
    load = 0.06 + 0.01 * rng.random(n)
    clock, times = time.thread_time, []
    for k in range(ticks):
        t0 = clock()
        m = sensors.measure(k, volts, amps, load)
        for i, nid in enumerate(scenario.node_ids):
            signals = {"PackVoltage": float(m.voltage[i]), "PackCurrent": float(m.current[i])}
            codec.encode("Sense", nid, signals, counter=k)
        times.append(clock() - t0)
    return float(np.median(times))


def node_per_tick(scenario, ticks: int) -> float:
    """Median CPU seconds per tick of the nodes' side: n x (Sense decoded, an estimator step,
    Soc encoded)."""
    codec = get_codec()
    ids = list(scenario.node_ids)
    estimators = []
    for nid in ids:
        config = SocEstimatorConfig.from_scenario(scenario, nid)
        assert config is not None
        estimators.append(SocEstimator(config))
    frames = [
        codec.encode("Sense", nid, {"PackVoltage": 50.0 + 0.01 * i, "PackCurrent": 6.0}, 0)
        for i, nid in enumerate(ids)
    ]
    dt_s = scenario.timing.period_s
    clock, times = time.thread_time, []
    for k in range(ticks):
        t0 = clock()
        for nid, msg, est in zip(ids, frames, estimators):
            sig = codec.decode(msg).signals
            soc = est.update(sig["PackVoltage"], sig["PackCurrent"], dt_s)
            codec.encode("Soc", nid, {"SocMeasured": soc, "Rest": int(est.rest)}, counter=k)
        times.append(clock() - t0)
    return float(np.median(times))


def repeated(fn, scenario, ticks: int, repeats: int) -> float:
    return float(np.median([fn(scenario, ticks) for _ in range(repeats)]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("counts", nargs="*", type=int, default=list(COUNTS))
    ap.add_argument("--ticks", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--substeps", type=int, default=10, help="Thevenin sub-steps per tick")
    args = ap.parse_args(argv)
    print(f"cost per tick, us (median CPU time per tick over {args.ticks} ticks, median of "
          f"{args.repeats} repeats; Thevenin: {args.substeps} sub-steps per tick)")  # fmt: skip
    head = ("nodes", "ideal", "thevenin", "sense", "node", "sensors", "sens/ideal", "sens/thev")
    print(" ".join(f"{h:>10}" for h in head))
    for n in args.counts:
        base = scenario_text(n, hours=1.0)
        ideal = loads_scenario(base, source=f"bench{n}.toml")
        plant = battery_plant(args.substeps)  # (case1_battery's [sensors] follow its plant)
        battery = base + plant[: plant.index("\n[sensors]")] + "\n"
        thevenin = loads_scenario(battery, source=f"bench{n}.toml")
        sensed = loads_scenario(battery + sensors_table(), source=f"bench{n}.toml")
        t_ideal = repeated(per_tick, ideal, args.ticks, args.repeats)
        t_thev = repeated(per_tick, thevenin, args.ticks, args.repeats)
        t_sense = repeated(sense_per_tick, sensed, args.ticks, args.repeats)
        t_node = repeated(node_per_tick, sensed, args.ticks, args.repeats)
        t_sens = t_sense + t_node
        row = [t * 1e6 for t in (t_ideal, t_thev, t_sense, t_node, t_sens)]
        print(f"{n:>10} " + " ".join(f"{x:>10.1f}" for x in row)
              + f" {t_sens / t_ideal:>10.1f} {t_sens / t_thev:>10.2f}")  # fmt: skip
    print(f"\nbus load the Sense and Soc frames add at {BITRATE // 1000} kbit/s "
          "(worst-case stuffing, 100 ms tick)")  # fmt: skip
    print(f"{'nodes':>6} {'profile':>8} {'without':>8} {'with':>8} {'added':>8} {'frames/s':>9}")
    for n in LOAD_COUNTS:
        ids = range(1, n + 1)
        for profile in ("off", "classic"):
            off = busload.node_load(ids, (BITRATE,), profile=profile)
            on = busload.node_load(ids, (BITRATE,), profile=profile, sensors=True)
            a, b = off.loads[BITRATE], on.loads[BITRATE]
            print(f"{n:>6} {profile:>8} {a:>8.1%} {b:>8.1%} {b - a:>8.1%} "
                  f"{on.frames_per_s - off.frames_per_s:>9.0f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
