"""CPU per frame of a real-time run on the simulated bus against python-can's virtual bus.

The same cut of a shipped scenario runs in real time in this process twice, on ``virtual``
and on ``simbus`` (bus_sim/runners/simbus_realtime.py), one after the other; per run: the
process's CPU time (:func:`time.process_time`, every thread: nodes, simulator, log, the
medium) per frame on the bus, and on the simulated bus the medium thread's own CPU per frame
(bus_sim/simbus/wallclock.py) and its delivery delay after the EOF. Frames counted are those
the run logged.

    python bench/bench_simbus_realtime.py [--scenario case4] [--hours 0.5] [--cycle-ms 20]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from scenario_files import shortened  # noqa: E402

from bus_sim.core.realtime import RealtimeOptions  # noqa: E402
from bus_sim.runners import run  # noqa: E402
from hil_scenarios.loader import load_scenario  # noqa: E402


def measure(scenario, options: RealtimeOptions, interface: str, log: str) -> dict:
    """One real-time run on ``interface``: CPU time (s), frames, the medium's figures."""
    cpu0, wall0 = time.process_time(), time.monotonic()
    done = run(scenario, log, realtime=options, interface=interface)
    cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
    frames = done.result.frames
    out = {"interface": interface, "cpu_s": cpu, "wall_s": wall, "frames": frames}
    if done.bus:
        report = done.bus[0]
        out["medium_cpu_per_frame_us"] = report.cpu_per_frame_s * 1e6
        if report.driver is not None:
            out["lag_mean_ms"] = report.driver.lag_mean_s * 1e3
            out["lag_max_ms"] = report.driver.lag_max_s * 1e3
        out["load_mean"] = report.stats.load_mean
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="case4")
    parser.add_argument("--hours", type=float, default=0.5)
    parser.add_argument("--cycle-ms", type=float, default=20.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        scenario = load_scenario(shortened(args.scenario, Path(tmp), args.hours))
        options = RealtimeOptions.make(scenario, cycle_ms=args.cycle_ms)
        rows = [
            measure(scenario, options, name, str(Path(tmp) / f"{name}.mcap"))
            for name in ("virtual", "simbus")
        ]
    for r in rows:
        per = r["cpu_s"] / max(r["frames"], 1) * 1e6
        extra = ""
        if "medium_cpu_per_frame_us" in r:
            extra = (
                f"; medium thread {r['medium_cpu_per_frame_us']:.1f} us/frame, delivery after "
                f"the EOF mean {r['lag_mean_ms']:.3f} ms, max {r['lag_max_ms']:.3f} ms, load "
                f"{r['load_mean']:.1%}"
            )
        print(
            f"{r['interface']:>8}: {r['frames']} frames, CPU {r['cpu_s']:.2f} s in "
            f"{r['wall_s']:.1f} s wall, {per:.1f} us CPU per frame{extra}"
        )
    v, s = rows
    ratio = (s["cpu_s"] / max(s["frames"], 1)) / max(v["cpu_s"] / max(v["frames"], 1), 1e-12)
    print(f"CPU per frame simbus / virtual: {ratio:.2f}x")


if __name__ == "__main__":
    main()
