"""Verdicts that never lie: ``run --check`` fails every degraded run, with the documented exit
codes (README "Verdicts and exit codes"), and the summary says what the metrics cover.

Each scenario is Case 1 with one change, short enough to run in a second or two:

- every node lost (scripted at 0.1 h of a 0.3 h run): no live node at the end;
- nodes 2 and 4 lost on the ring of 4: the live graph splits into {1} and {3};
- every node's Cmd with a bad CRC: no Cmd is ever accepted;
- faster funnel gains and Est delayed by 14 ticks: the funnel and the SoC bound are exceeded
  (the same gains without the delay are within the bounds: the control);
- a detected loss the scenario did not script (events of a node process run) fails, rejoined
  or not, and the summary gives the loss and rejoin ticks.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from bus_sim.cli import main
from hil_scenarios import shipped
from hil_scenarios.loader import load_scenario

CASE1 = shipped("case1").read_text(encoding="utf-8")


def _scenario(tmp_path: Path, name: str, hours: float, extra: str = "", **subs) -> Path:
    text = re.sub(r"(?m)^duration_h = .*$", f"duration_h = {hours}", CASE1)
    for key, value in subs.items():
        text, n = re.subn(rf"(?m)^{key} = .*$", f"{key} = {value}", text)
        assert n == 1, key
    path = tmp_path / f"{name}.toml"
    path.write_text(text + extra, encoding="utf-8")
    return path


def _losses(*nodes: int, t_h: float) -> str:
    return "".join(f'\n[[faults]]\nkind = "node_loss"\nnode = {n}\nt_h = {t_h}\n' for n in nodes)


def _run(capsys, path: Path, *extra: str) -> tuple[int, str]:
    log = path.with_suffix(".mcap")
    code = main(["run", str(path), "-o", str(log), "-q", *extra])
    return code, capsys.readouterr().out


def _verdict(out: str) -> str:
    return next(line for line in out.splitlines() if line.startswith("verdict"))


def test_every_node_lost_fails_check_and_says_no_node_is_covered(tmp_path, capsys):
    path = _scenario(tmp_path, "all_lost", 0.3, _losses(1, 2, 3, 4, t_h=0.1))
    code, out = _run(capsys, path, "--check", "--summary-json", str(tmp_path / "s.json"))
    assert code == 1, out
    assert "outside: no live node at the end" in _verdict(out)
    assert "metrics over 0 of 4 nodes" in out
    assert "run ends at 0.3 h" in out  # not at the last answered tick (0.097 h)
    assert out.count("scripted node_loss at t = 0.1") >= 4
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["exit_code"] == 1 and summary["ok"] is False
    assert summary["coverage"]["covered"] == [] and summary["ticks"]["reached"] == 109
    assert summary["metrics"]["checks"]["a live node"] is False
    # without --check the run completed: 0
    code, _ = _run(capsys, path)
    assert code == 0


def test_a_split_graph_fails_check_with_figures_per_part(tmp_path, capsys):
    path = _scenario(tmp_path, "split", 0.5, _losses(2, 4, t_h=0.2))
    code, out = _run(capsys, path, "--check")
    assert code == 1, out
    assert "live graph split into 1 | 3" in _verdict(out)
    assert "part 1 of the split graph (nodes 1):" in out
    assert "part 2 of the split graph (nodes 3):" in out
    assert "metrics over 2 of 4 nodes (over the remaining nodes)" in out


def test_no_cmd_accepted_gives_the_summary_and_fails_check(tmp_path, capsys):
    extra = '\n[[faults]]\nkind = "bad_crc"\nmessages = ["Cmd"]\nt_h = 0.0\n'
    path = _scenario(tmp_path, "no_cmd", 0.1, extra)
    code, out = _run(capsys, path, "--check")
    assert code == 1, out
    assert "no Cmd arrived" in out
    rejected = next(line for line in out.splitlines() if line.startswith("rejected by the sim"))
    for node in (1, 2, 3, 4):
        assert f"node {node}: bad_crc 37" in rejected  # ticks 0..36 of 0.1 h
    code, out = _run(capsys, path)
    assert code == 0 and "no Cmd arrived" in out  # it completed; only --check judges


def test_a_bound_exceeded_fails_check_and_its_control_passes(tmp_path, capsys):
    fast = {"lambda": 10.0, "k_r": 20.0}  # settled from 0.71 h: the bounds apply in 1.5 h
    control = _scenario(tmp_path, "fast", 1.5, **fast)
    code, out = _run(capsys, control, "--check")
    assert code == 0 and "all within paper bounds" in _verdict(out), out
    delayed = _scenario(
        tmp_path, "fast_delay", 1.5, '\n[[faults]]\nkind = "delay"\nticks = 14\nt_h = 0.0\n', **fast
    )
    code, out = _run(capsys, delayed, "--check")
    assert code == 1, out
    assert "outside: funnel held, SoC error" in _verdict(out)


def test_duration_h_cuts_the_run_and_the_log_remembers(tmp_path, capsys):
    from bus_sim.logs.log_trace import load_run

    log = tmp_path / "cut.mcap"
    code = main(["run", str(shipped("case1")), "-o", str(log), "-q", "--duration-h", "0.25"])
    out = capsys.readouterr().out
    assert code == 0 and "ticks: 91 of 91 planned" in out, out
    logged = load_run(str(log))
    assert logged.scenario.timing.duration_h == 0.25 and logged.last_sync_tick == 90
    assert logged.run_info["duration_h"] == "0.25"
    assert main(["run", str(shipped("case1")), "--duration-h", "11", "-o", str(log)]) == 2
    assert "--duration-h 11: at most the scenario's timing.duration_h = 10 h" in (
        capsys.readouterr().err
    )


def test_an_unscripted_loss_fails_rejoined_or_not(tmp_path):
    from bus_sim.analysis.outcome import evaluate_trace
    from bus_sim.reference.runner import simulate

    sc = load_scenario(_scenario(tmp_path, "short", 0.5))
    trace = simulate(sc, "fixed")
    dt = sc.timing.period_h
    loss = {
        "kind": "heartbeat_loss",
        "node": 2,
        "t_h": 40 * dt,
        "detail": {"last_heard_tick": 37, "silence_ticks": 3, "t_silent_h": 38 * dt},
    }
    clean = evaluate_trace(trace, sc)
    assert clean.ok and clean.exit_code(True) == 0
    back = evaluate_trace(trace, sc, events=[loss, {"kind": "boot_up", "node": 2, "t_h": 50 * dt}])
    assert not back.ok and back.exit_code(True) == 1 and back.exit_code(False) == 0
    assert "node 2: lost (not scripted) at tick 38" in back.verdict()
    text = back.losses[0].text()
    assert (
        "from tick 38" in text and "declared at tick 40" in text and "rejoined at tick 50" in text
    )
    gone = evaluate_trace(trace, sc, events=[loss])
    assert "not back" in gone.losses[0].text() and not gone.ok
    # a scripted loss of the same node is the paper's Case 3: no problem
    scripted = load_scenario(_scenario(tmp_path, "scripted", 0.5, _losses(2, t_h=0.1)))
    ok = evaluate_trace(simulate(scripted, "fixed"), scripted, events=[loss])
    assert ok.ok, ok.verdict()
    assert "(over the remaining nodes)" in ok.coverage_line()


def test_a_run_that_ends_early_exits_3(tmp_path, capsys, monkeypatch):
    """A log whose last Sync is before the planned end (e.g. the simulator was killed and the
    log salvaged) reads incomplete: exit 3 whatever --check says."""
    from bus_sim.analysis.outcome import evaluate_trace
    from bus_sim.reference.runner import simulate

    sc = load_scenario(_scenario(tmp_path, "short", 0.5))
    trace = simulate(sc, "fixed")
    early = evaluate_trace(trace, sc, reached_ticks=100)
    assert early.exit_code(False) == 3 and early.exit_code(True) == 3
    assert "ended at tick 99 of 180 planned" in early.verdict()
    assert evaluate_trace(trace, sc, reached_ticks=181).exit_code(True) == 0


@pytest.mark.parametrize("cmd", ["simulate"])
def test_simulate_check_fails_on_a_split_graph(tmp_path, capsys, cmd):
    path = _scenario(tmp_path, "split_ref", 0.5, _losses(2, 4, t_h=0.2))
    assert main([cmd, str(path), "--check"]) == 1
    out = capsys.readouterr().out
    assert "live graph split into 1 | 3" in _verdict(out)
    assert main([cmd, str(_scenario(tmp_path, "ok_ref", 0.5)), "--check"]) == 0


@pytest.mark.parametrize("options", [[], ["--realtime", "--cycle-ms", "10", "-i", "virtual"]])
def test_the_summary_reads_its_log_once(tmp_path, capsys, monkeypatch, options):
    """run's summary (metrics, verdict, losses, rejoins, real-time figures) from one read."""
    from bus_sim.mcaplog import reader

    opened: list[str] = []
    original = reader.McapFile.__init__

    def counting(self, file, *args, **kwargs):
        opened.append(str(file))
        original(self, file, *args, **kwargs)

    monkeypatch.setattr(reader.McapFile, "__init__", counting)
    path = _scenario(tmp_path, "once", 0.1, _losses(3, t_h=0.05))
    code, out = _run(capsys, path, *options)
    assert code == 0 and "loss: node 3: scripted" in out, out
    assert opened.count(str(path.with_suffix(".mcap"))) == 1, opened


def test_cmds_missing_in_the_middle_of_a_lockstep_run_fail_check(tmp_path, capsys):
    """Node 2's Cmd frames fail their CRC from 0.1 h to 0.2 h: the plant held a stale set-point
    for 36 ticks; the run is still complete and node 2 is live at the end."""
    extra = (
        '\n[[faults]]\nkind = "bad_crc"\nnode = 2\nmessages = ["Cmd"]\n'
        "t_start_h = 0.1\nt_end_h = 0.2\n"
    )
    code, out = _run(capsys, _scenario(tmp_path, "gap", 0.3, extra), "--check")
    assert code == 1, out
    assert "node 2: no Cmd in 36 of 109 ticks (first tick 36)" in _verdict(out)
    assert "metrics over all 4 nodes" in out
