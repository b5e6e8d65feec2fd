"""Faults applied by the bus simulator on Case 1 (issue 7): random frame loss, garbage frames."""

from __future__ import annotations

from pathlib import Path

from bus_sim.inloop import run_in_loop
from bus_sim.log_trace import load_run
from bus_sim.mcap_can import iter_json
from bus_sim.metrics import compute
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario


def _case1_with(tmp_path: Path, fault: str) -> Path:
    path = tmp_path / "case1_fault.toml"
    path.write_text(Path(shipped("case1")).read_text() + "\n[[faults]]\n" + fault)
    return path


def test_random_frame_loss_5_percent_holds_the_funnel(tmp_path):
    # 5 % of the Meas frames the simulator sends and 5 % of every frame each node listens to
    # (Sync excepted, see bus_sim.faults) are lost from t = 0.01 h (after the first tick).
    # Measured with seed 7: 702 Meas frames not sent, 504..554 receptions lost per node, funnel
    # held, err_power 3.7e-4 (bound 5e-3), err_soc 4.6e-3 (bound 5e-3).
    scenario = load_scenario(
        _case1_with(tmp_path, 'kind = "frame_loss"\nt_start_h = 0.01\nrate = 0.05\nseed = 7\n')
    )
    log = tmp_path / "loss.mcap"
    result = run_in_loop(scenario, str(log), reply_timeout_s=1.0)
    assert result.timeouts == 0
    n_meas = scenario.n * (scenario.timing.n_ticks + 1)
    assert 0.04 * n_meas < result.meas_lost < 0.06 * n_meas
    assert all(lost > 300 for lost in result.node_lost.values())
    logged = load_run(str(log))
    m = compute(logged.trace, logged.scenario)
    assert m.funnel_held and m.violations == 0
    assert all(m.within_bounds.values()), m.within_bounds
    events = [rec for _, _, rec in iter_json(str(log), "/sim/events")]
    assert [(e["kind"], e["detail"]["phase"], e["detail"]["rate"]) for e in events] == [
        ("frame_loss", "start", 0.05)
    ]
