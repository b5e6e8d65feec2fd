"""Sweep the random frame-loss rate on Case 1 (issue 7's figure): funnel and bounds per rate.

Usage: python bench/sweep_frame_loss.py [RATE ...] [--seed N]

Each rate is one ``frame_loss`` fault from t = 0.01 h to the end (bus_sim/faults.py: Meas frames
the simulator does not send, and receptions lost at every node, Sync excepted), run through the
in-process lockstep runner; the metrics come from the log.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from bus_sim.log_trace import load_run
from bus_sim.metrics import compute
from bus_sim.runners import run_in_loop
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario

DEFAULT_RATES = (0.0, 0.05, 0.1, 0.14, 0.16, 0.17, 0.18, 0.2, 0.3)


def run_rate(rate: float, seed: int, workdir: Path):
    text = Path(shipped("case1")).read_text() + (
        f'\n[[faults]]\nkind = "frame_loss"\nt_start_h = 0.01\nrate = {rate}\nseed = {seed}\n'
    )
    scen = workdir / f"case1_loss_{rate}.toml"
    scen.write_text(text)
    log = workdir / f"case1_loss_{rate}.mcap"
    result = run_in_loop(load_scenario(scen), str(log), reply_timeout_s=1.0)
    logged = load_run(str(log))
    return result, compute(logged.trace, logged.scenario)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rates", nargs="*", type=float, default=DEFAULT_RATES)
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    print(
        "rate   meas_lost  rx_lost  funnel  violations  err_power  err_soc   bound_soc  all_bounds"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for rate in args.rates:
            result, m = run_rate(rate, args.seed, Path(tmp))
            print(
                f"{rate:<6g} {result.meas_lost:>9}  {sum(result.node_lost.values()):>7}  "
                f"{str(m.funnel_held):<6}  {m.violations:>10}  {m.err_power:.2e}   "
                f"{m.err_soc:.2e}  {m.bound_soc:.2e}   {all(m.within_bounds.values())}"
            )


if __name__ == "__main__":
    main()
