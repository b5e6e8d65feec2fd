"""Options that the scenario contradicts: ``--estimator`` other than ppc under event-triggered
Est (the loader's rule, hil_scenarios/communication.py, applied to the override by
hil_scenarios.loader.check_estimator_override), and ``--key-file`` for a scenario without a
``[security]`` profile. One line, exit 2, before any run starts."""

from __future__ import annotations

import pytest
from runstop import RunStarted as _Started
from runstop import block_runs

from bus_sim.cli import main
from dbc.errors import ScenarioError
from hil_scenarios import shipped
from hil_scenarios.loader import loads_scenario

EVENT = str(shipped("case1_event"))
CASE1 = str(shipped("case1"))


@pytest.fixture
def no_run(monkeypatch):
    block_runs(monkeypatch, reference=True)


def _one_error_line(capsys, *needles: str) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.strip().splitlines() if "warning:" not in line]
    assert len(lines) == 1, err
    assert "error: " in lines[0], lines[0]
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


# ---- --estimator under event-triggered Est -------------------------------------------------


@pytest.mark.parametrize("kind", ["linear", "prescribed_time"])
@pytest.mark.parametrize(
    "command",
    [
        ["run", EVENT, "-q", "--duration-h", "0.05"],
        ["run", EVENT, "-q", "-i", "virtual"],
        ["node", "--node-id", "1", EVENT],
        ["simulate", EVENT, "--duration-h", "0.5"],
    ],
    ids=["run", "run-virtual", "node", "simulate"],
)
def test_estimator_override_obeys_the_event_rule(tmp_path, capsys, no_run, command, kind):
    argv = [*command, "--estimator", kind]
    if command[0] == "run":
        argv += ["-o", str(tmp_path / "x.mcap")]
    assert main(argv) == 2
    _one_error_line(capsys, f"--estimator {kind}", "needs the ppc estimator")
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize("command", [["run", EVENT, "-q"], ["simulate", EVENT]], ids=["run", "sim"])
def test_estimator_ppc_on_an_event_scenario_is_accepted(tmp_path, capsys, no_run, command):
    argv = [*command, "--estimator", "ppc", "--duration-h", "0.05"]
    if command[0] == "run":
        argv += ["-o", str(tmp_path / "x.mcap")]
    with pytest.raises(_Started):
        main(argv)


def test_estimator_override_of_a_periodic_scenario_is_accepted(tmp_path, no_run):
    with pytest.raises(_Started):
        main(["run", CASE1, "-q", "--estimator", "linear", "-o", str(tmp_path / "x.mcap")])


def test_event_comparators_obey_the_rule_too():
    text = (
        shipped("case1_event")
        .read_text()
        .replace('kind = "ppc"\n', 'kind = "ppc"\ncompare = ["linear"]\n', 1)
    )
    with pytest.raises(ScenarioError, match=r"estimator\.compare\[0\]: event-triggered Est needs"):
        loads_scenario(text, "event_compare.toml")


# ---- --key-file without [security] ----------------------------------------------------------


@pytest.mark.parametrize(
    "extra",
    [[], ["-i", "virtual"], ["--processes"], ["--realtime"]],
    ids=["simbus", "virtual", "processes", "realtime"],
)
def test_key_file_without_a_security_profile_is_refused(tmp_path, capsys, no_run, extra):
    keys = tmp_path / "no-such-keys.txt"  # missing: it would never be read
    argv = ["run", CASE1, "-q", "--key-file", str(keys), "-o", str(tmp_path / "x.mcap"), *extra]
    assert main(argv) == 2
    _one_error_line(capsys, f"--key-file {keys}: the scenario has no [security] profile")
    assert not (tmp_path / "x.mcap").exists()


def test_key_file_with_profile_off_is_refused(tmp_path, capsys, no_run):
    scenario = tmp_path / "off.toml"
    scenario.write_text(
        shipped("case1").read_text() + '\n[security]\nprofile = "off"\n', encoding="utf-8"
    )
    keys = tmp_path / "keys.txt"
    keys.write_text("")
    keys.chmod(0o600)
    argv = ["run", str(scenario), "-q", "--key-file", str(keys), "-o", str(tmp_path / "x.mcap")]
    assert main(argv) == 2
    _one_error_line(capsys, "the scenario has no [security] profile")


def test_key_file_with_a_security_profile_reaches_the_run(tmp_path, no_run):
    argv = ["run", str(shipped("case1_attack")), "-q", "--key-file", str(tmp_path / "k.txt"),
            "-o", str(tmp_path / "x.mcap")]  # fmt: skip
    with pytest.raises(_Started):
        main(argv)


@pytest.mark.parametrize("command", [["sim", CASE1], ["node", "--node-id", "1", CASE1]])
def test_sim_and_node_refuse_a_key_file_without_security(tmp_path, capsys, command):
    keys = tmp_path / "k.txt"  # missing: it would never be read
    assert main([*command, "--key-file", str(keys), "-i", "virtual", "-c", "kf"]) == 2
    _one_error_line(capsys, f"--key-file {keys}: the scenario has no [security] profile")
