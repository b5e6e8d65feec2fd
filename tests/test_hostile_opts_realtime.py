"""``--cycle-ms`` against ``--time-scale``, and time scales whose tick no timer can keep.

The rule (bus_sim/core/realtime.py, RealtimeOptions.make): one tick per node cycle. The
simulator's period in wall time is ``period_s / time_scale``, the node timer ``cycle_ms``;
given both they must agree within a relative 1e-9; the period must be 1 ms .. 1 h of wall
time. Every refusal comes before a run starts (the runner, or the node's bus, is never
reached): one line, exit 2."""

from __future__ import annotations

import pytest
from runstop import RunStarted as _Started
from runstop import block_runs

from bus_sim.cli import main
from bus_sim.core.realtime import RealtimeOptions
from dbc.errors import BessHilError
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario

CASE1 = str(shipped("case1"))  # period_s = 10


@pytest.fixture
def no_run(monkeypatch):
    block_runs(monkeypatch)


def _one_error_line(capsys, *needles: str) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.strip().splitlines() if "warning:" not in line]
    assert len(lines) == 1, err
    assert "error: " in lines[0], lines[0]
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def _run(tmp_path, *options: str) -> list[str]:
    return ["run", CASE1, "--realtime", "-q", "-o", str(tmp_path / "rt.mcap"), *options]


@pytest.mark.parametrize("processes", [[], ["--processes"]], ids=["threads", "processes"])
def test_cycle_and_time_scale_that_disagree_are_refused(tmp_path, capsys, no_run, processes):
    # --time-scale 50: the simulator fires every 10 s / 50 = 200 ms; --cycle-ms 10: nodes at 10 ms
    argv = _run(tmp_path, "--cycle-ms", "10", "--time-scale", "50", *processes)
    assert main(argv) == 2
    _one_error_line(capsys, "--cycle-ms 10", "--time-scale 50", "200 ms", "10 ms")
    assert not (tmp_path / "rt.mcap").exists()


def test_cycle_and_time_scale_that_agree_pass_the_check(tmp_path, capsys, no_run):
    with pytest.raises(_Started):  # reaches the runner: accepted
        main(_run(tmp_path, "--cycle-ms", "10", "--time-scale", "1000"))


@pytest.mark.parametrize(
    ("scale", "needle"),
    [("1e-9", "1e+10 s of wall time"), ("0.001", "10000 s of wall time"), ("1e6", "1e-05 s")],
)
def test_a_time_scale_beyond_the_tick_bounds_is_refused(tmp_path, capsys, no_run, scale, needle):
    assert main(_run(tmp_path, "--time-scale", scale)) == 2
    _one_error_line(capsys, "--time-scale", needle, "1 ms .. 1 h")


def test_a_cycle_below_a_millisecond_is_refused(tmp_path, capsys, no_run):
    with pytest.raises(SystemExit) as exc:
        main(_run(tmp_path, "--cycle-ms", "0.5"))
    assert exc.value.code == 2
    _one_error_line(capsys, "argument --cycle-ms: 0.5 is outside [1, 3.6e+06]")


def test_time_scale_alone_sets_the_cycle():
    scenario = load_scenario(CASE1)
    opts = RealtimeOptions.make(scenario, time_scale=1000.0)
    assert opts.cycle_s == pytest.approx(0.01)
    assert opts.tick_wall_s(scenario) == pytest.approx(opts.cycle_s)
    # the node processes get both, and they agree
    args = opts.node_args()
    again = RealtimeOptions.make(
        scenario,
        float(args[args.index("--cycle-ms") + 1]),
        float(args[args.index("--time-scale") + 1]),
    )
    assert again == opts
    with pytest.raises(BessHilError, match="1 ms .. 1 h"):
        RealtimeOptions.make(scenario, time_scale=1e-9)


@pytest.mark.parametrize(
    ("options", "needle"),
    [
        (["--realtime", "--cycle-ms", "10", "--time-scale", "50"], "disagree"),
        (["--realtime", "--time-scale", "1e-9"], "1 ms .. 1 h"),
        (["--time-scale", "100"], "only a --realtime node"),
    ],
)
def test_node_refuses_before_it_opens_its_bus(capsys, no_run, options, needle):
    assert main(["node", "--node-id", "1", CASE1, *options]) == 2
    _one_error_line(capsys, needle)


def test_run_help_states_the_rule(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "1 ms .. 1 h of wall time" in out
