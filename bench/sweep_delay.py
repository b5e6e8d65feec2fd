"""Sweep the Est delay on Case 1 (issue 7's figure): funnel and bounds per delay in periods.

Usage: python bench/sweep_delay.py [TICKS ...] [--jitter J] [--seed N]

Each delay is one ``delay`` fault on every node from t = 0.01 h to the end (bus_sim/faults.py:
every node's Est frames reach its neighbours ``ticks`` periods late, held by the receivers and
handed over after their Sync of the later tick), run through the in-process lockstep runner;
the metrics come from the log. 0 is the plain run (the neighbours' values of the previous tick,
the bus's normal information pattern).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from bus_sim.log_trace import load_run
from bus_sim.metrics import compute
from bus_sim.runners import run_in_loop
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario

DEFAULT_TICKS = (0, 1, 2, 3, 4, 5, 6, 8, 10, 14)


def run_delay(ticks: int, jitter: int, seed: int, workdir: Path):
    text = Path(shipped("case1")).read_text() + (
        f'\n[[faults]]\nkind = "delay"\nt_start_h = 0.01\nticks = {ticks}\n'
        f"jitter = {jitter}\nseed = {seed}\n"
    )
    scen = workdir / f"case1_delay_{ticks}.toml"
    scen.write_text(text)
    log = workdir / f"case1_delay_{ticks}.mcap"
    result = run_in_loop(load_scenario(scen), str(log), reply_timeout_s=2.0)
    logged = load_run(str(log))
    return result, compute(logged.trace, logged.scenario)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("ticks", nargs="*", type=int, default=DEFAULT_TICKS)
    parser.add_argument("--jitter", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(
        "ticks  jitter  held    funnel  max_xi  violations  err_power  err_soc   all_bounds  wall_s"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for ticks in args.ticks:
            started = time.perf_counter()
            result, m = run_delay(ticks, args.jitter, args.seed, Path(tmp))
            held = sum(f.held for f in result.node_faults.values())
            print(
                f"{ticks:<6} {args.jitter:<7} {held:<7} {str(m.funnel_held):<6}  "
                f"{max(m.max_xi_power, m.max_xi_soc):<6.3f}  {m.violations:>10}  "
                f"{m.err_power:.2e}   {m.err_soc:.2e}  {str(all(m.within_bounds.values())):<10}  "
                f"{time.perf_counter() - started:.1f}"
            )


if __name__ == "__main__":
    main()
